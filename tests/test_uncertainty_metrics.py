"""Uncertainty metrics against hand-computed values on tiny arrays."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import norm, rankdata

from stereo_unc.errors import InvalidInputError, SizeMismatchError
from stereo_unc.evaluation import uncertainty_metrics as U


def test_sparsification_hand_values_worst_ordering() -> None:
    err = np.array([1.0, 2.0, 3.0, 4.0])
    unc = np.array([4.0, 3.0, 2.0, 1.0])  # most uncertain on the smallest error: worst possible
    sp = U.sparsification(err, unc, steps=4)
    np.testing.assert_allclose(sp["fractions"], [0, 0.25, 0.5, 0.75])
    np.testing.assert_allclose(sp["curve"], [2.5, 3.0, 3.5, 4.0])
    np.testing.assert_allclose(sp["oracle"], [2.5, 2.0, 1.5, 1.0])
    assert U.ause(sp) == pytest.approx(1.125)
    assert U.aurg(sp) == pytest.approx(-0.5625)
    assert U.ause(err, unc, steps=4) == pytest.approx(1.125)  # err/unc form computes the same curve
    with pytest.raises(InvalidInputError):
        U.ause(err)


def test_sparsification_perfect_uncertainty_has_zero_ause_and_positive_aurg() -> None:
    err = np.array([0.5, 4.0, 1.0, 8.0, 2.0, 0.1])
    sp = U.sparsification(err, err * 3 + 1, steps=6)
    assert U.ause(sp) == pytest.approx(0.0)
    assert U.aurg(sp) > 0


def test_sparsification_bad3_and_normalised() -> None:
    err = np.array([0.0, 5.0, 0.0, 5.0])
    unc = np.array([0.0, 1.0, 2.0, 3.0])
    sp = U.sparsification(err, unc, steps=4, metric="bad3")
    np.testing.assert_allclose(sp["curve"], [50.0, 100 / 3, 50.0, 0.0])
    np.testing.assert_allclose(sp["oracle"], [50.0, 100 / 3, 0.0, 0.0])
    spn = U.sparsification(err, unc, steps=4, metric="bad3", normalise=True)
    np.testing.assert_allclose(spn["curve"], np.array([50.0, 100 / 3, 50.0, 0.0]) / 50)
    with pytest.raises(InvalidInputError):
        U.sparsification(err, unc, metric="rmse")  # type: ignore[arg-type]


def test_sparsification_ignores_non_finite_pixels() -> None:
    err = np.array([1.0, np.nan, 3.0, np.inf])
    unc = np.array([1.0, 2.0, np.nan, 1.0])
    sp = U.sparsification(err, unc, steps=2)
    np.testing.assert_allclose(sp["curve"], [1.0, 1.0])


def test_auc_confidence_hand_values_and_optimum() -> None:
    err = np.array([0.0, 0.0, 5.0, 5.0])
    r = U.auc_confidence(err, err, None, tau=3, step=0.25)
    np.testing.assert_allclose(r["curve"], [0, 0, 1 / 3, 1 / 2])
    assert r["auc"] == pytest.approx(7 / 48)
    assert r["eps"] == 0.5
    assert r["opt"] == pytest.approx(0.5 + 0.5 * np.log(0.5))


def test_auc_optimum_formula_equals_area_of_ideal_curve() -> None:
    rng = np.random.default_rng(0)
    err = rng.exponential(2.0, 200_000)
    r = U.auc_confidence(err, err, None, tau=3, step=0.001)
    assert r["auc"] == pytest.approx(r["opt"], abs=2e-4)
    rand = U.auc_confidence(err, rng.random(err.size), None, tau=3)
    assert rand["auc"] == pytest.approx(0.95 * rand["eps"], abs=5e-3)  # flat curve on [0.05, 1]


def test_auc_confidence_kitti_criterion_and_gt_mask() -> None:
    err = np.array([4.0, 4.0, 0.0])
    gt = np.array([10.0, 100.0, np.inf])
    r = U.auc_confidence(err, np.array([0.0, 1.0, 2.0]), gt, tau=3, criterion="kitti", step=0.5)
    assert r["eps"] == 0.5  # 4 px is 40 % of 10 but only 4 % of 100; the inf-GT pixel is dropped
    with pytest.raises(InvalidInputError):
        U.auc_confidence(err, err, None, criterion="kitti")


def test_spearman_monotone_reversed_and_ties() -> None:
    e = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    assert U.spearman(e**2, e) == pytest.approx(1.0)
    assert U.spearman(-e, e) == pytest.approx(-1.0)
    u = np.array([1.0, 1.0, 2.0, 3.0, 3.0])
    expected = np.corrcoef(rankdata(u), rankdata(e))[0, 1]  # average ranks for ties
    assert U.spearman(u, e) == pytest.approx(expected)
    assert np.isnan(U.spearman(np.ones(5), e))


def test_spearman_subsamples_deterministically() -> None:
    rng = np.random.default_rng(1)
    e = rng.random(5000)
    u = e + rng.normal(0, 0.3, e.size)
    a, b = U.spearman(u, e, max_pixels=1000), U.spearman(u, e, max_pixels=1000)
    assert a == b and a != U.spearman(u, e)
    assert a == pytest.approx(U.spearman(u, e), abs=0.08)


def _smooth_field(rng: np.random.Generator, h: int, w: int, k: int) -> np.ndarray:
    """Noise averaged over k x k cells: spatially correlated over about k pixels."""
    coarse = rng.normal(size=(-(-h // k), -(-w // k)))
    return np.kron(coarse, np.ones((k, k)))[:h, :w]


def test_spearman_block_ci_exact_relation_and_mask() -> None:
    rng = np.random.default_rng(2)
    e = rng.random((40, 60))
    e[:5] = np.nan  # not used
    ci = U.spearman_block_ci(e**3, e, block=8, n_boot=50)
    assert ci["rho"] == pytest.approx(1.0) and ci["lo"] == pytest.approx(1.0) and ci["hi"] == pytest.approx(1.0)
    assert ci["n_blocks"] == 8 * 5  # rows 5..39 touch tiles 0..4, columns 0..59 tiles 0..7


def test_spearman_block_ci_is_wider_than_a_pixel_bootstrap_on_correlated_maps() -> None:
    rng = np.random.default_rng(4)
    h, w = 96, 128
    e = _smooth_field(rng, h, w, 16) + 0.3 * rng.normal(size=(h, w))
    u = e + _smooth_field(rng, h, w, 16) * 1.5  # relation blurred by a correlated nuisance
    pix = U.spearman_block_ci(u, e, block=1, n_boot=100)
    blk = U.spearman_block_ci(u, e, block=16, n_boot=100)
    assert pix["rho"] == blk["rho"] and pix["lo"] <= pix["rho"] <= pix["hi"] and blk["lo"] <= blk["rho"] <= blk["hi"]
    assert blk["hi"] - blk["lo"] > 3.0 * (pix["hi"] - pix["lo"])


def test_spearman_block_ci_covers_zero_without_relation_and_is_deterministic() -> None:
    rng = np.random.default_rng(5)
    e, u = _smooth_field(rng, 64, 64, 8), _smooth_field(rng, 64, 64, 8)
    a = U.spearman_block_ci(u, e, block=8, n_boot=200, seed=1)
    assert a["lo"] < 0.0 < a["hi"]
    assert a == U.spearman_block_ci(u, e, block=8, n_boot=200, seed=1)
    with pytest.raises(SizeMismatchError):
        U.spearman_block_ci(u, e[:10])
    with pytest.raises(InvalidInputError):
        U.spearman_block_ci(u, e, level=1.0)


def test_spearman_block_ci_paired_difference() -> None:
    rng = np.random.default_rng(6)
    h, w = 64, 96
    e = np.abs(_smooth_field(rng, h, w, 8) + 0.5 * rng.normal(size=(h, w)))
    good = e + 0.3 * rng.normal(size=(h, w))
    poor = e + 1.5 * rng.normal(size=(h, w))
    same = U.spearman_block_ci(good, e, block=8, n_boot=100, ref=(good, e))
    assert same["diff"] == 0.0 and same["diff_lo"] == 0.0 and same["diff_hi"] == 0.0
    d = U.spearman_block_ci(good, e, block=8, n_boot=100, ref=(poor, e))
    assert d["ref_rho"] == pytest.approx(U.spearman(poor, e))
    assert d["diff"] == pytest.approx(d["rho"] - d["ref_rho"]) and 0.0 < d["diff_lo"] <= d["diff"] <= d["diff_hi"]
    poor[:8] = np.nan  # pixels missing in the reference are left out of both
    assert U.spearman_block_ci(good, e, block=8, n_boot=10, ref=(poor, e))["n_blocks"] == 7 * 12
    with pytest.raises(SizeMismatchError):
        U.spearman_block_ci(good, e, ref=(poor[:5], e))


def test_coverage_calibration_and_sharpness() -> None:
    lo, hi = np.zeros(4), np.ones(4)
    gt = np.array([0.5, 1.0, 1.5, np.inf])
    assert U.coverage(lo, hi, gt) == pytest.approx(2 / 3)
    assert U.coverage(lo, hi, gt, mask=np.array([1, 1, 0, 0], bool)) == 1.0
    assert U.calibration_curve([0.5, 0.9], [0.4, 0.95]) == pytest.approx(0.075)
    assert U.sharpness(np.array([0.0, 1.0]), np.array([2.0, 5.0])) == pytest.approx(3.0)
    with pytest.raises(SizeMismatchError):
        U.calibration_curve([0.5], [0.4, 0.6])


def test_summarise_uncertainty_on_calibrated_gaussian_predictions() -> None:
    rng = np.random.default_rng(3)
    n = 40_000
    sigma = rng.uniform(0.2, 3.0, n)
    gt = rng.uniform(5, 50, n)
    pred = gt + rng.normal(0, sigma)
    err = np.abs(pred - gt)
    levels = (0.5, 0.68, 0.9, 0.95)
    intervals = {lv: (pred - norm.ppf(0.5 + lv / 2) * sigma, pred + norm.ppf(0.5 + lv / 2) * sigma)
                 for lv in levels}
    nll = 0.5 * np.log(2 * np.pi * sigma**2) + 0.5 * ((pred - gt) / sigma) ** 2
    s = U.summarise_uncertainty(err, sigma, gt, steps=20, intervals=intervals, nll=nll)
    for lv in levels:
        assert s[f"coverage@{lv:g}"] == pytest.approx(lv, abs=0.01)
    assert s["auce"] < 0.01
    assert s["sharpness@0.68"] == pytest.approx(2 * norm.ppf(0.84) * sigma.mean(), rel=1e-9)
    assert s["nll"] == pytest.approx(nll.mean())
    assert s["spearman"] > 0.3 and s["aurg_epe"] > 0 and s["ause_epe"] > 0
    sp = U.sparsification(err, sigma, 20)
    assert s["ause_epe"] == pytest.approx(U.ause(sp)) and s["pixels"] == n and s["steps"] == 20
    assert s["auc_conf"] >= s["auc_opt"]
    var = U.summarise_uncertainty(err, sigma**2, gt, steps=20)["err2_over_var"]
    assert var == pytest.approx(1.0, abs=0.03)  # Gaussian errors with exactly this variance
    assert U.summarise_uncertainty(err, 1e6 * sigma**2, gt)["err2_over_var"] < 1e-5
