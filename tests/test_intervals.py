"""predict --interval: half-widths of the central predictive intervals of the calibrated mixture."""

import json

import numpy as np
import pytest
from conftest import run_cli

from stereo_unc import mogel
from stereo_unc.errors import OptionError
from stereo_unc.inference.intervals import check_levels, level_key
from stereo_unc.inference.predictor import Predictor
from stereo_unc.io.tiff import read_tiff


def test_levels_are_checked_and_named():
    assert check_levels([0.68, 0.95, 0.68]) == (0.68, 0.95)
    assert level_key(0.68) == "68" and level_key(0.955) == "95.5"
    for bad in (0.0, 1.0, 1.5, -0.1):
        with pytest.raises(OptionError):
            check_levels([bad])


def test_half_widths_are_the_mixture_intervals(small_pair):
    left, right, _ = small_pair
    pr = Predictor("default", threads=1)
    p = pr.predict(left, right, max_disp=32, keep_params=True, intervals=(0.68, 0.95))
    _, hi = mogel.interval(p.params, 0.68)
    ref = (hi - p.params.gamma[..., 0]).numpy()
    np.testing.assert_allclose(p.intervals["68"], ref, rtol=1e-4, atol=1e-4)
    # leaving out components with <= 1e-6 of the responsibility moves q by ~1e-5 relative, never outward
    exact, pruned = mogel.half_width(p.params, 0.95, prune=0.0), mogel.half_width(p.params, 0.95)
    assert np.abs(pruned / exact - 1).max() < 1e-4 and (pruned <= exact * (1 + 1e-9)).all()
    np.testing.assert_allclose(exact, (mogel.interval(p.params, 0.95)[1] - p.params.gamma[..., 0]).numpy(),
                               rtol=1e-5, atol=1e-5)
    assert (p.intervals["95"] > p.intervals["68"]).all() and (p.intervals["68"] > 0).all()
    assert "intervals" in p.meta["timings_s"]
    # the calibration widens them: without it (scale 1, no power, no tail) they are narrower on average
    raw = Predictor("default", threads=1)
    raw.calibration_scale, raw.calibration_power, raw.calibration_tail = 1.0, 0.0, 1.0
    assert raw.predict(left, right, max_disp=32, intervals=(0.68,)).intervals["68"].mean() < p.intervals["68"].mean()
    # at half size they come back at the input size, in input px
    half = pr.predict(left, right, max_disp=32, scale=0.5, intervals=(0.68,))
    assert half.intervals["68"].shape == left.shape[:2]
    banded = pr.predict(left, right, max_disp=32, tile_rows=32, tile_overlap=16, intervals=(0.68,))
    assert banded.intervals["68"].shape == left.shape[:2] and np.isfinite(banded.intervals["68"]).all()
    assert pr.predict(left, right, max_disp=32).intervals == {}  # asked for per call


def test_sgbm_has_no_intervals(small_pair):
    left, right, _ = small_pair
    with pytest.raises(OptionError, match="MoG-EL"):
        Predictor("sgbm").predict(left, right, max_disp=32, intervals=(0.68,))


def test_predict_cli_writes_the_half_widths(tmp_path, pair_files, capsys):
    lp, rp = pair_files
    out = tmp_path / "o"
    code, _, _ = run_cli(["predict", str(lp), str(rp), "-o", str(out), "--max-disp", "32", "--interval", "0.68",
                          "--threads", "1"], capsys)
    assert code == 0
    hw, meta = read_tiff(out / "scene_left_halfwidth68.tiff")
    assert hw.shape == (96, 160) and (hw > 0).all() and meta["units"] == "px"
    rec = json.loads((out / "scene_left.json").read_text())
    assert rec["options"]["intervals"] == [0.68] and rec["weights"]["runtime"] == "torch"
    assert rec["files"]["halfwidth68_tiff"].endswith("scene_left_halfwidth68.tiff")
    assert rec["value_ranges"]["halfwidth68"][1] == pytest.approx(float(hw.max()))


@pytest.mark.parametrize("extra", [["--interval", "1.5"], ["--interval", "0.68", "--weights", "sgbm"],
                                   ["--interval", "0.68", "--runtime", "lite"]])
def test_predict_cli_refuses_bad_intervals_in_one_line(tmp_path, pair_files, capsys, extra):
    lp, rp = pair_files
    out = tmp_path / "o"
    code, _, err = run_cli(["predict", str(lp), str(rp), "-o", str(out), "--max-disp", "32", *extra], capsys)
    assert code == 2 and err.count("\n") == 1 and "--interval" in err and "Traceback" not in err
    assert not out.exists()


def test_a_texture_calibration_widens_each_image_by_its_factor(small_pair):
    """With a texture power the predictor's scale for an image is mogel_maps.image_scale of its texture: every
    half-width and every beta grows by that factor (squared for beta), the disparity does not change."""
    from stereo_unc.mogel_maps import image_scale, image_texture

    left, right, _ = small_pair
    base = Predictor("default", threads=1)
    base.calibration_texture_power = 0.0
    tex = Predictor("default", threads=1)
    tex.calibration_texture_power = -0.6
    a = base.predict(left, right, max_disp=32, intervals=(0.68,), keep_params=True)
    b = tex.predict(left, right, max_disp=32, intervals=(0.68,), keep_params=True)
    assert np.array_equal(a.disparity, b.disparity)
    t = b.meta["calibration_image"]["texture"]
    assert t == pytest.approx(image_texture(left), rel=1e-3)  # the demo pair needs no photometric change
    f = image_scale(1.0, -0.6, t)
    assert b.meta["calibration_image"]["scale"] == pytest.approx(base.calibration_scale * f, rel=1e-5)
    np.testing.assert_allclose(b.intervals["68"], a.intervals["68"] * f, rtol=1e-4)
    np.testing.assert_allclose(b.params.beta.numpy(), a.params.beta.numpy() * f * f, rtol=1e-4)
    assert "calibration_image" not in a.meta and b.meta["predictor"]["calibration_texture_power"] == -0.6
