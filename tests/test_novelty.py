"""The novelty term (stereo_unc.novelty): global statistics of an image, the reference range of a weights record,
the distance and novelty, the split it moves, and both runtimes' use of the default's ``[novelty]`` table."""

from __future__ import annotations

import math
import zlib

import cv2
import numpy as np
import pytest

from stereo_unc.errors import WeightsError
from stereo_unc.mogel_maps import ensemble_split
from stereo_unc.novelty import (
    FEATURES,
    MARGIN,
    NOVELTY_MAX,
    NoveltyReference,
    image_novelty,
    image_statistics,
    log_statistics,
    novelty_of,
    reference_for,
)


def _grey(img: np.ndarray) -> np.ndarray:
    return np.repeat(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)[..., None], 3, axis=2)


def _noisy(img: np.ndarray, sigma: float) -> np.ndarray:
    rng = np.random.default_rng(zlib.crc32(f"novelty/{sigma}".encode()))
    return np.clip(np.rint(img + rng.normal(0.0, sigma, img.shape)), 0, 255).astype(np.uint8)


def test_statistics_of_known_images() -> None:
    red = np.zeros((16, 16, 3), np.uint8)
    red[..., 0] = 200
    s = image_statistics(red)
    assert s["colourfulness"] == pytest.approx(0.3 * math.hypot(200.0, 100.0))
    assert s["luma_mean"] == pytest.approx(0.299 * 200) and s["luma_contrast"] == pytest.approx(0.0, abs=1e-9)
    stripes = np.zeros((16, 16), np.uint8)
    stripes[:8] = 255
    g = image_statistics(stripes)  # grey [H,W]: no colour; half black, half white rows at 1/4 size
    assert g["colourfulness"] == 0.0 and g["luma_mean"] == pytest.approx(127.5)
    assert g["luma_contrast"] == pytest.approx(127.5)
    with pytest.raises(ValueError, match="image_statistics"):
        image_statistics(np.zeros((4, 4, 2), np.uint8))


def test_sensor_noise_hardly_moves_the_statistics_and_grey_removes_the_colour() -> None:
    """Noise is aleatoric: at sigma 8 every statistic moves by less than 3 %; a grey copy has no colour."""
    from stereo_unc.data.synthetic import render_pair

    left = render_pair(0)["left"]
    clean, noisy = image_statistics(left), image_statistics(_noisy(left, 8.0))
    for f in FEATURES:
        assert noisy[f] == pytest.approx(clean[f], rel=0.03)
    assert clean["colourfulness"] > 10 and image_statistics(_grey(left))["colourfulness"] == 0.0


def _ref() -> NoveltyReference:
    return NoveltyReference.fit([{"colourfulness": c, "luma_mean": m, "luma_contrast": k}
                                 for c, m, k in ((20.0, 90.0, 40.0), (40.0, 120.0, 60.0), (30.0, 100.0, 50.0))])


def test_reference_range_distance_and_novelty() -> None:
    ref = _ref()
    assert ref.images == 3 and ref.low[0] == pytest.approx(math.log(20.0)) and ref.high[0] == pytest.approx(
        math.log(40.0))
    inside = {"colourfulness": 25.0, "luma_mean": 110.0, "luma_contrast": 45.0}
    assert not ref.excess(inside).any()
    assert image_novelty(np.full((8, 8, 3), 100, np.uint8), ref)["outside"] == ["colourfulness", "luma_contrast"]
    far = dict(inside, colourfulness=0.0)  # log(max(0, 1)) = 0: log(20) / spread spreads below the range
    assert ref.excess(far)[0] == pytest.approx(math.log(20.0) / ref.spread[0] - MARGIN)
    assert ref.excess(far)[1:].sum() == 0
    near = dict(inside, luma_mean=120.0 * math.exp(0.9 * MARGIN * ref.spread[1]))  # within the margin: inside
    assert not ref.excess(near).any()
    beyond = dict(inside, luma_mean=120.0 * math.exp(1.5 * MARGIN * ref.spread[1]))
    assert ref.excess(beyond)[1] == pytest.approx(0.5 * MARGIN)
    assert novelty_of(0.0) == 0.0 and novelty_of(1.0) == pytest.approx(NOVELTY_MAX * (1 - math.exp(-1)))
    values = [novelty_of(d) for d in (0.0, 0.5, 1.0, 3.0, 30.0)]
    assert values == sorted(values) and values[-1] <= NOVELTY_MAX
    with pytest.raises(ValueError):
        novelty_of(-1.0)
    with pytest.raises(ValueError, match="at least 2"):
        NoveltyReference.fit([inside])


def test_tables_round_trip_and_bad_tables_are_one_line_errors() -> None:
    ref = _ref()
    back = NoveltyReference.from_table(ref.to_table(), "here")
    assert np.allclose(back.low, ref.low, atol=1e-6) and back.images == 3
    good = ref.to_table()
    bad = [("not a table", "must be a table"), ({**good, "features": ["x"]}, "features"),
           ({**good, "low": [1.0]}, "low must be"), ({**good, "high": [0.0, 0.0, 0.0]}, "must not exceed"),
           ({**good, "spread": [0.0, 1.0, 1.0]}, "spread must be"), ({**good, "images": -1}, "images"),
           ({**good, "low": [float("nan"), 1.0, 1.0]}, "finite")]
    for table, msg in bad:
        with pytest.raises(WeightsError, match=msg) as e:
            NoveltyReference.from_table(table, "weights record x")
        assert "\n" not in str(e.value) and "weights record x" in str(e.value)


def test_novelty_moves_the_agreed_part_and_keeps_the_total() -> None:
    rng = np.random.default_rng(1)
    ale = rng.uniform(0.1, 2.0, (4, 5)).astype(np.float32)
    epi = rng.uniform(0.1, 2.0, (4, 5)).astype(np.float32)
    var = rng.uniform(0.0, 3.0, (4, 5)).astype(np.float32)
    plain, moved = ensemble_split(ale, epi, var), ensemble_split(ale, epi, var, 0.4)
    total = ale.astype(np.float64) + epi
    assert np.allclose(moved["aleatoric"] + moved["epistemic"], total, rtol=1e-6)
    assert np.allclose(moved["aleatoric"], 0.6 * plain["aleatoric"], rtol=1e-6)
    assert np.allclose(moved["epistemic"], plain["epistemic"] + 0.4 * plain["aleatoric"], rtol=1e-6)
    assert np.array_equal(ensemble_split(ale, epi, var, 0.0)["epistemic"], plain["epistemic"])
    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError, match="novelty"):
            ensemble_split(ale, epi, var, bad)


def test_the_default_reference_is_the_ensembles_training_images() -> None:
    """The default's table: colour, brightness and contrast of real road and indoor frames (144 images)."""
    from stereo_unc.weights import get_record

    rec = get_record("default")
    ref = reference_for({"sha256": rec.sha256, "weights": rec.name})
    assert ref is not None and ref.images == 144
    lo, hi = np.exp(ref.low), np.exp(ref.high)
    assert 5 < lo[0] < hi[0] < 150 and 40 < lo[1] < hi[1] < 230 and 10 < lo[2] < hi[2] < 120
    assert reference_for({"sha256": "0" * 64, "weights": "x"}) is None


@pytest.fixture(scope="module")
def in_range_pair() -> tuple[np.ndarray, np.ndarray]:
    """The first small synthetic pair (seeds 0..19) that, blended towards its grey copy, lies inside the default's
    range in every statistic."""
    from stereo_unc.data.synthetic import SynthConfig, render_pair
    from stereo_unc.weights import get_record

    rec = get_record("default")
    ref = reference_for({"sha256": rec.sha256, "weights": rec.name})
    assert ref is not None
    for seed in range(20):
        s = render_pair(seed, SynthConfig(height=64, width=120, max_disp=20.0))
        for w in np.linspace(1.0, 0.0, 21):
            views = [np.clip(np.rint(w * v + (1 - w) * _grey(v)), 0, 255).astype(np.uint8)
                     for v in (s["left"], s["right"])]
            if not ref.excess(image_statistics(views[0])).any():
                return views[0], views[1]
    pytest.fail("no blend of a synthetic pair lies inside the default's novelty range")


def test_both_runtimes_report_the_novelty_and_split_grey_input_towards_epistemic(in_range_pair) -> None:
    """Inside the range nothing moves (novelty 0); its grey copy is outside: the same total, half of the agreed
    part moved to the epistemic map, in the torch and the lite runtime alike."""
    from stereo_unc.inference.predictor import Predictor
    from stereo_unc.lite.predictor import LitePredictor

    left, right = in_range_pair
    runs = {}
    for runtime, pred in (("torch", Predictor("default")), ("lite", LitePredictor("default"))):
        clean, grey = pred.predict(left, right, max_disp=32), pred.predict(_grey(left), _grey(right), max_disp=32)
        assert clean.meta["novelty"]["novelty"] == 0.0 and clean.meta["novelty"]["outside"] == []
        nov = grey.meta["novelty"]
        assert nov["outside"] == ["colourfulness"] and 0.45 < nov["novelty"] <= NOVELTY_MAX
        share = [float(np.median(p.epistemic / p.total)) for p in (clean, grey)]
        assert share[1] > share[0] + 0.3
        assert np.allclose(grey.aleatoric + grey.epistemic, grey.total, rtol=1e-5)
        assert np.allclose(grey.mogel_aleatoric + grey.mogel_epistemic, grey.total, rtol=1e-5)
        runs[runtime] = grey
    assert runs["torch"].meta["novelty"] == runs["lite"].meta["novelty"]


def test_log_statistics_floor() -> None:
    assert log_statistics({"colourfulness": 0.0, "luma_mean": 1.0, "luma_contrast": math.e})[0] == 0.0
    assert log_statistics({"colourfulness": 0.5, "luma_mean": 1.0, "luma_contrast": math.e})[2] == pytest.approx(1.0)


def test_predict_writes_the_novelty_into_the_sidecar(tmp_path, cli) -> None:
    """A grey pair (a mono camera's PNGs): the sidecar says which statistic lies outside and by how much."""
    import json

    from stereo_unc.data.synthetic import SynthConfig, render_pair
    from stereo_unc.io.images import write_png

    s = render_pair(1, SynthConfig(height=64, width=120, max_disp=20.0))
    lp, rp = tmp_path / "mono_left.png", tmp_path / "mono_right.png"
    write_png(lp, cv2.cvtColor(s["left"], cv2.COLOR_RGB2GRAY))
    write_png(rp, cv2.cvtColor(s["right"], cv2.COLOR_RGB2GRAY))
    code, _, err = cli(["predict", str(lp), str(rp), "-o", str(tmp_path / "out"), "--max-disp", "32"])
    assert code == 0, err
    nov = json.loads((tmp_path / "out" / "mono_left.json").read_text())["novelty"]
    assert "colourfulness" in nov["outside"] and nov["statistics"]["colourfulness"] == 0.0
    assert 0.45 < nov["novelty"] <= NOVELTY_MAX and nov["distance"] > 3


def test_eval_reports_each_pairs_novelty_and_how_many_lie_outside(tmp_path, cli) -> None:
    """Random-texture pairs (colourful, high contrast: outside the default's range) through ``eval``: each image's
    novelty and the aggregate count."""
    import json

    from tests.test_eval_cli import generic_args, make_generic

    make_generic(tmp_path, n=2, h=64, w=112)
    code, out, err = cli(["eval", *generic_args(tmp_path), "--json", "-"])
    assert code == 0, err
    res = json.loads(out)
    novs = [r["novelty"] for r in res["per_image"]]
    assert len(novs) == 2 and all(0 < n <= NOVELTY_MAX for n in novs)
    assert res["aggregate"]["novelty"] == {"mean": pytest.approx(float(np.mean(novs))), "images_outside": 2,
                                           "images": 2}
