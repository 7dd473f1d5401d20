"""Matching a very differently exposed right view to the left (stereo_unc.inference.view_match)."""

from __future__ import annotations

import numpy as np

from stereo_unc.inference.photometric import prepare_pair
from stereo_unc.inference.view_match import MIN_DIFFERENCE, histogram_difference, match_to, match_views


def _view(seed: int = 0, h: int = 64, w: int = 96) -> np.ndarray:
    rng = np.random.default_rng(seed)
    grey = np.clip(rng.normal(120.0, 40.0, (h, w)), 0, 255)
    return np.stack([grey, 0.8 * grey + 20, 0.6 * grey + 40], axis=2).round().astype(np.uint8)


def _exposed(img: np.ndarray, gain: float, gamma: float) -> np.ndarray:
    return np.clip(255.0 * (gain * img / 255.0) ** gamma, 0, 255).round().astype(np.uint8)


def test_histogram_difference_is_the_mean_level_shift() -> None:
    left = _view()
    assert histogram_difference(left, left) == 0.0
    shifted = np.clip(left.astype(int) + 20, 0, 255).astype(np.uint8)
    assert abs(histogram_difference(left, shifted) - 20.0) < 1.0


def test_similar_views_pass_through_bit_for_bit() -> None:
    left = _view()
    right = np.roll(left, -3, axis=1)  # the same scene seen shifted: no exposure difference
    out, m = match_views(left, right)
    assert out is right and not m.applied and m.difference < MIN_DIFFERENCE
    assert m.record()["applied"] is False and m.record()["after_grey"] is None


def test_a_differently_exposed_right_view_is_brought_back_and_the_left_never_changes() -> None:
    left = _view()
    right = _exposed(np.roll(left, -3, axis=1), gain=1.5, gamma=0.7)
    keep = left.copy()
    out, m = match_views(left, right)
    assert m.applied and m.difference >= MIN_DIFFERENCE and m.after < 0.1 * m.difference
    np.testing.assert_array_equal(left, keep)
    # a monotone change of the same content is undone up to rounding
    unclipped = right < 250
    assert np.abs(out.astype(int) - np.roll(left, -3, axis=1).astype(int))[unclipped].mean() < 2.0
    assert match_to(left[..., 0], right[..., 0]).shape == left.shape[:2]  # grey images too


def test_prepare_pair_matches_first_and_records_it() -> None:
    left = _view()
    right = _exposed(left, gain=0.6, gamma=1.3)
    meta: dict = {}
    lo, ro = prepare_pair(left, right, meta, denoise=False)  # (these random views would count as very noisy)
    assert meta["view_match"]["applied"] and not meta["exposure"]["applied"] and lo is left
    assert histogram_difference(lo, ro) < 2.0
    off: dict = {}
    _, r2 = prepare_pair(left, right, off, view_match=False)
    assert "view_match" not in off and histogram_difference(left, r2) >= MIN_DIFFERENCE


def test_predictor_matches_for_the_network_only(small_pair) -> None:
    from stereo_unc.inference.predictor import Predictor
    from stereo_unc.models.registry import create_model
    from stereo_unc.weights import LoadedWeights

    left, right, _ = small_pair
    right = _exposed(right, gain=0.5, gamma=1.4)
    loaded = LoadedWeights(create_model("hybrid-sgbm", {"K": 2, "width": 8, "levels": 3}).eval(), "t", "", "t")
    got = Predictor(loaded=loaded).predict(left, right, max_disp=32)
    assert got.meta["view_match"]["applied"] and got.meta["view_match"]["after_grey"] < 3.0
    assert "view_match" not in Predictor(loaded=loaded, view_match=False).predict(left, right, max_disp=32).meta
    assert "view_match" not in Predictor("sgbm").predict(left, right, max_disp=32).meta
