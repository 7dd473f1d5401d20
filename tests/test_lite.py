"""The torch-free runtime (stereo_unc.lite): the same outputs as the torch predictor, never importing torch, its ONNX
graphs sha256-checked, and ``--runtime`` selection."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F  # noqa: N812

from stereo_unc.process import tune_malloc

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module", autouse=True)
def _kept_heap():
    tune_malloc()  # as the CLI does: freed tensors reused instead of faulted in afresh (slow in this VM)
    yield


@pytest.fixture(scope="module")
def demo_pair() -> tuple[np.ndarray, np.ndarray]:
    from stereo_unc.data.samples import motorcycle

    return motorcycle()


@pytest.fixture(scope="module")
def predictors():
    from stereo_unc.inference.predictor import Predictor
    from stereo_unc.lite.predictor import LitePredictor

    torch.set_num_threads(1)
    return Predictor("default", threads=1), LitePredictor("default", threads=1)


def _assert_close(ref, lite) -> None:
    """The tolerances of issue 22: disparity within 1e-3 px; aleatoric / epistemic within a relative 1e-3 on 99.9 %
    of the pixels; components equal on >= 99.9 %; the same meta keys."""
    assert ref.disparity.shape == lite.disparity.shape and lite.disparity.dtype == np.float32
    assert float(np.abs(ref.disparity - lite.disparity).max()) <= 1e-3
    for k in ("aleatoric", "epistemic"):
        a, b = getattr(ref, k), getattr(lite, k)
        assert b.dtype == np.float32
        rel = np.abs(a - b) / np.maximum(np.abs(a), 1e-12)
        assert float(np.quantile(rel, 0.999)) <= 1e-3, k
    assert lite.components.dtype == ref.components.dtype
    assert float((ref.components == lite.components).mean()) >= 0.999
    assert set(ref.meta) == set(lite.meta)
    assert set(ref.meta["timings_s"]) == set(lite.meta["timings_s"])
    assert set(ref.meta["predictor"]) == set(lite.meta["predictor"])
    assert lite.meta["predictor"]["runtime"] == "lite" and ref.meta["predictor"]["runtime"] == "torch"
    for k in ("range", "max_disp", "max_disp_source", "view_match", "exposure", "denoise", "input_size", "scale",
              "outputs", "notes"):
        assert ref.meta.get(k) == lite.meta.get(k), k
    assert ref.meta["range_guard"]["max_disp"] == lite.meta["range_guard"]["max_disp"]
    s, t = ref.meta["summary"], lite.meta["summary"]
    np.testing.assert_allclose(t["pi"], s["pi"], atol=2e-5)
    for k in ("epistemic_image", "aleatoric_image", "responsibility_entropy"):
        assert t[k] == pytest.approx(s[k], rel=1e-4), k


def test_lite_equals_torch_on_the_demo_pair(demo_pair, predictors):
    ref, lite = (p.predict(*demo_pair) for p in predictors)
    assert ref.meta["exposure"]["applied"] is False
    _assert_close(ref, lite)


def test_lite_equals_torch_on_an_odd_crop_and_a_dark_pair(demo_pair, predictors):
    left, right = demo_pair
    crop = (left[100:257, 200:403], right[100:257, 200:403])  # 203 x 157: padding and odd half sizes
    dark = tuple((v[:240, :320].astype(np.float32) * 0.15).astype(np.uint8) for v in demo_pair)
    for pair in (crop, dark):
        ref, lite = (p.predict(*pair) for p in predictors)
        _assert_close(ref, lite)
    assert lite.meta["exposure"]["applied"] is True and lite.meta["exposure"]["gain"] > 1.25


def test_lite_tiles_and_scales_like_torch(demo_pair, predictors):
    left, right = (v[:240, :320] for v in demo_pair)
    ref, lite = (p.predict(left, right, tile_rows=96, tile_overlap=48) for p in predictors)
    assert lite.meta["tiling"] == ref.meta["tiling"]
    _assert_close(ref, lite)
    ref, lite = (p.predict(left, right, scale=0.5, max_disp=64) for p in predictors)
    _assert_close(ref, lite)


def test_numpy_steps_match_pytorchs_operators():
    """The numpy resampling, pooling and moments that both runtimes call give what PyTorch's operators and the
    torch MoG-EL maths give."""
    from stereo_unc import mogel, mogel_maps
    from stereo_unc.classical import resample
    from stereo_unc.classical.cues import avg_pool_same

    rng = np.random.default_rng(0)
    for (h, w), size in (((5, 7), (9, 14)), ((8, 6), (16, 12)), ((13, 11), (25, 21))):
        a = rng.standard_normal((3, h, w)).astype(np.float32)
        ref = F.interpolate(torch.from_numpy(a)[None], size=size, mode="bilinear", align_corners=False)[0].numpy()
        np.testing.assert_allclose(resample.bilinear(a, size), ref, atol=1e-6)
    g = rng.random((2, 9, 12)).astype(np.float32)
    g[:, :, :5] = 0.3  # flat: E[x^2] - E[x]^2 cancels, the summation order must be torch's
    for k in (3, 7):
        ref = F.avg_pool2d(torch.from_numpy(g)[:, None], k, 1, k // 2, count_include_pad=False)[:, 0].numpy()
        np.testing.assert_array_equal(avg_pool_same(g, k), ref)
    x = np.concatenate([rng.standard_normal(4000).astype(np.float32) * 8,
                        np.array([-200, -30, -17, 0, 1e-8, 19.9, 20, 20.1, 89, 1e4, np.inf, -np.inf], np.float32)])
    with np.errstate(over="ignore"):
        ref = np.where(x > 20, x, np.log1p(np.exp(x.astype(np.float64)))).astype(np.float32)
    got = mogel_maps.softplus(x)
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, ref, rtol=5e-7, atol=0)
    np.testing.assert_allclose(got, F.softplus(torch.from_numpy(x)).numpy(), rtol=1e-6, atol=0)
    assert np.isnan(mogel_maps.softplus(np.full(64, np.nan, np.float32))).all()  # NaN in, NaN out
    mog = rng.standard_normal((4 * 3, 5, 6)).astype(np.float32) * 3
    got = mogel_maps.pixel_moments(mog, 3, 1.7, alpha_min=2.0, power=0.3)
    ref = mogel.pixel_moments(torch.from_numpy(mog)[None], 3, 1.7, alpha_min=2.0, power=0.3)
    np.testing.assert_allclose(got.aleatoric, ref.aleatoric[0].numpy(), rtol=1e-5)
    np.testing.assert_allclose(got.epistemic, ref.epistemic[0].numpy(), rtol=1e-5)
    np.testing.assert_array_equal(got.component, ref.component[0].numpy())
    ties = np.zeros((5, 3, 4), np.float32)
    ties[2], ties[4] = 1.0, 1.0  # the first of equal maxima, as torch's max(...).indices and numpy's argmax
    ties[:, 0, 0] = [0.0, 3.0, 3.0, -1.0, 2.0]
    np.testing.assert_array_equal(mogel_maps.first_argmax(ties), ties.argmax(0))
    np.testing.assert_array_equal(mogel_maps.first_argmax(mog[:3]), mog[:3].argmax(0))
    half = rng.standard_normal((4 * 3, 4, 5)).astype(np.float32)
    up = F.interpolate(torch.from_numpy(half)[None], size=(8, 10), mode="bilinear", align_corners=False)
    m = mogel.pixel_moments(up, 3, alpha_min=2.0)
    ref = torch.log(m.aleatoric + m.epistemic + 1e-6)[0].numpy()
    got = mogel_maps.branch_log_variance(half, 3, 2.0, (8, 10))
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5)
    # the forward asks for the unpadded corner only (crop): the same pixels, in row chunks of any size
    cut = mogel_maps.branch_log_variance(half, 3, 2.0, (8, 10), chunk=3, crop=(7, 9))
    np.testing.assert_array_equal(cut, got[:7, :9])
    with pytest.raises(ValueError, match="crop"):
        mogel_maps.branch_log_variance(half, 3, 2.0, (8, 10), crop=(9, 10))
    with pytest.raises(ValueError, match="twice"):
        mogel_maps.branch_log_variance(half, 3, 2.0, (9, 10))


def test_calibration_tail_scales_alpha_and_beta_after_the_calibration():
    """``calibration_tail`` t: alpha -> t alpha and beta -> t beta after mogel.rescale (the rule both runtimes use)."""
    from stereo_unc import mogel
    from stereo_unc import mogel_maps as LM

    rng = np.random.default_rng(1)
    k, t, s, pw = 3, 1.8, 1.4, 0.3
    mog = rng.standard_normal((4 * k, 4, 5)).astype(np.float32) * 2
    raw = torch.from_numpy(mog).permute(1, 2, 0)  # [..., 4K]
    raw = torch.cat([torch.zeros(4, 5, 1), raw[..., : 2 * k], mogel.alpha_floor_raw(raw[..., 2 * k : 3 * k], 2.0),
                     raw[..., 3 * k :]], -1)
    p = mogel.rescale(mogel.activate(raw, k), s, pw)
    p = mogel.MoGParams(logits=p.logits, p=p.p, gamma=p.gamma, nu=p.nu, alpha=t * p.alpha, beta=t * p.beta)
    ref = mogel.moments(p)
    got = LM.pixel_moments(mog, k, s, alpha_min=2.0, power=pw, tail=t)
    np.testing.assert_allclose(got.aleatoric, ref.aleatoric.numpy(), rtol=2e-5)
    np.testing.assert_allclose(got.epistemic, ref.epistemic.numpy(), rtol=2e-5)


def _write_pair(tmp_path: Path, demo_pair) -> tuple[Path, Path]:
    from stereo_unc.io.images import write_png

    lp, rp = tmp_path / "in" / "moto_left.png", tmp_path / "in" / "moto_right.png"
    lp.parent.mkdir()
    write_png(lp, demo_pair[0][:200, :300])
    write_png(rp, demo_pair[1][:200, :300])
    return lp, rp


def test_predict_auto_runs_lite_without_torch_and_writes_what_torch_writes(tmp_path, demo_pair, cli):
    from stereo_unc.io.pfm import read_pfm
    from stereo_unc.io.tiff import read_tiff

    lp, rp = _write_pair(tmp_path, demo_pair)
    code = ("import sys; from stereo_unc.cli.app import main\n"
            "try:\n    main(sys.argv[1:])\nexcept SystemExit as e:\n    assert not e.code, e.code\n"
            "assert 'torch' not in sys.modules, 'torch was imported'\n")
    args = ["predict", str(lp), str(rp), "-o", str(tmp_path / "lite"), "--threads", "1"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0, r.stderr
    rc, _, err = cli(["predict", str(lp), str(rp), "-o", str(tmp_path / "torch"), "--runtime", "torch",
                      "--threads", "1"])
    assert rc == 0, err
    a, b = tmp_path / "lite", tmp_path / "torch"
    assert sorted(p.name for p in a.iterdir()) == sorted(p.name for p in b.iterdir())
    side_a, side_b = (json.loads((d / "moto_left.json").read_text()) for d in (a, b))
    assert side_a["weights"]["runtime"] == "lite" and side_b["weights"]["runtime"] == "torch"
    assert set(side_a) == set(side_b) and set(side_a["timings_s"]) == set(side_b["timings_s"])
    assert side_a["files"].keys() == side_b["files"].keys()
    da, db = read_pfm(a / "moto_left_disp.pfm"), read_pfm(b / "moto_left_disp.pfm")
    assert float(np.abs(da - db).max()) <= 1e-3
    for name in ("moto_left_aleatoric.tiff", "moto_left_epistemic.tiff"):
        x, y = read_tiff(a / name)[0], read_tiff(b / name)[0]
        assert x.dtype == y.dtype and x.shape == y.shape
        assert float(np.quantile(np.abs(x - y) / np.maximum(np.abs(y), 1e-12), 0.999)) <= 1e-3
    from stereo_unc.io.images import read_image_raw

    ca, cb = (read_image_raw(d / "moto_left_components.png") for d in (a, b))
    assert float((ca == cb).mean()) >= 0.999


def test_runtime_lite_refuses_weights_without_graphs_in_one_line(tmp_path, pair_files, tiny_checkpoint, cli):
    lp, rp = pair_files
    for w in ("sgbm", str(tiny_checkpoint)):
        rc, _, err = cli(["predict", str(lp), str(rp), "-o", str(tmp_path / "o"), "--weights", w,
                          "--runtime", "lite"])
        assert rc == 2 and err.strip().count("\n") == 0 and "--runtime lite" in err, err
    rc, _, err = cli(["predict", str(lp), str(rp), "-o", str(tmp_path / "o"), "--runtime", "fast"])
    assert rc == 2 and "--runtime must be one of" in err
    from stereo_unc.lite.select import choose_runtime

    assert choose_runtime("auto", "sgbm") == "torch" and choose_runtime("auto", str(tiny_checkpoint)) == "torch"
    assert choose_runtime("auto", "default") == "lite" and choose_runtime("torch", "default") == "torch"
    assert choose_runtime("auto", "default", batch=2) == "torch"
    assert choose_runtime("auto", "default", amp=True) == "torch"
    assert choose_runtime("auto", "default", device="cuda") == "torch"


def test_a_tampered_graph_is_refused(tmp_path, monkeypatch, pair_files, cli):
    from stereo_unc.errors import WeightsError
    from stereo_unc.lite import graphs
    from stereo_unc.lite.predictor import LitePredictor
    from stereo_unc.weights import WEIGHTS_DIR

    for p in [*WEIGHTS_DIR.glob("*.onnx"), *WEIGHTS_DIR.glob("*.pt")]:
        shutil.copy(p, tmp_path / p.name)
    monkeypatch.setattr(graphs, "weights_dirs", lambda: [tmp_path])
    LitePredictor("default")  # the untouched copies load
    victim = next(tmp_path.glob("*.cue.onnx"))
    data = bytearray(victim.read_bytes())
    data[-10] ^= 0x01
    victim.write_bytes(bytes(data))
    with pytest.raises(WeightsError, match="does not match the sha256"):
        LitePredictor("default")
    lp, rp = pair_files
    rc, _, err = cli(["predict", str(lp), str(rp), "-o", str(tmp_path / "o"), "--runtime", "lite"])
    assert rc == 7 and "does not match the sha256" in err and err.strip().count("\n") == 0, err
    data[-10] ^= 0x01
    victim.write_bytes(bytes(data))
    pt = next(tmp_path.glob("*.pt"))  # the weights the graphs read (external data): tampering is refused too
    weights = bytearray(pt.read_bytes())
    weights[len(weights) // 2] ^= 0x01
    pt.write_bytes(bytes(weights))
    with pytest.raises(WeightsError, match="does not match the sha256"):
        LitePredictor("default")
    pt.unlink()
    with pytest.raises(WeightsError, match="not in"):
        LitePredictor("default")
    shutil.copy(WEIGHTS_DIR / pt.name, pt)
    victim.unlink()
    with pytest.raises(WeightsError, match="not installed"):
        LitePredictor("default")


def test_graphs_exported_from_another_weights_file_are_refused(monkeypatch):
    import dataclasses

    from stereo_unc.errors import WeightsError
    from stereo_unc.lite.graphs import lite_spec, verify_graphs
    from stereo_unc.weights import get_record

    rec = get_record("default")
    spec = lite_spec(rec)
    assert spec is not None and set(spec.graphs) == {"refine", "unc", "cue", "member0", "member1"}
    other = dataclasses.replace(rec, sha256="0" * 64)
    with pytest.raises(WeightsError, match="exported from another weights file"):
        verify_graphs(other, spec)


def test_the_shipped_graphs_are_the_export_of_the_shipped_weights():
    """python -m stereo_unc.lite.export is deterministic and the record's [lite] sha256 are its output's."""
    import hashlib

    from stereo_unc.lite.export import export_graphs, externalize
    from stereo_unc.lite.graphs import lite_spec
    from stereo_unc.weights import get_record, load_weights

    rec = get_record("default")
    spec = lite_spec(rec)
    assert spec is not None and spec.source_sha256 == rec.sha256
    pt = rec.installed_path
    graphs = {n: externalize(d, pt) for n, d in export_graphs(load_weights("default").model).items()}
    for name, data in graphs.items():
        assert hashlib.sha256(data).hexdigest() == spec.graphs[name].sha256, name
        assert len(data) == spec.graphs[name].size_bytes
    # the weights are read from the .pt (ONNX external data): the graphs hold the structure only
    assert sum(len(d) for d in graphs.values()) < 0.05 * pt.stat().st_size
    assert spec.config == load_weights("default").model.cfg.to_dict()


def test_each_shipped_graph_computes_what_its_module_computes():
    """Each graph, run by cv2.dnn, against the torch module it was exported from, at sizes other than the traced
    ones (odd sizes for the cue head, whose 2x2 pooling is inside its graph)."""
    from stereo_unc.lite.graphs import Graph, lite_spec, verify_graphs
    from stereo_unc.weights import get_record, load_weights

    rec = get_record("default")
    spec = lite_spec(rec)
    assert spec is not None
    paths = verify_graphs(rec, spec)
    model = load_weights("default").model.eval()
    g = torch.Generator().manual_seed(0)
    cases = {"refine": (lambda x: model.refine(x)[0], model.refine.in_channels, (48, 80)),
             "unc": (lambda x: model.unc(x, mog_full=False)[1], model.unc.in_channels, (32, 112)),
             "cue": (model.cue.half, model.cue.l1[0].in_channels, (37, 51))}
    for name, (module, cin, hw) in cases.items():
        x = torch.rand(1, cin, *hw, generator=g)
        with torch.no_grad():
            ref = module(x)[0].numpy()
        got = Graph(paths[name])(x[0].numpy())
        assert got.shape == ref.shape, name
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-4 * max(1.0, float(np.abs(ref).max())), err_msg=name)


def test_both_predictors_meet_the_protocol_the_runner_takes(predictors):
    from stereo_unc.inference.protocol import StereoPredictor

    for p in predictors:
        assert isinstance(p, StereoPredictor), type(p).__name__
    assert not isinstance(object(), StereoPredictor)


def test_the_memory_plan_sizes_lite_by_its_own_footprint(predictors):
    from stereo_unc.inference.memory_plan import CUE_HYBRID_BYTES, LITE_HYBRID_BYTES, estimate_memory

    ref, lite = predictors
    w, h = 2964, 1988
    assert estimate_memory(lite, w, h, 256) - estimate_memory(ref, w, h, 256) == \
        pytest.approx((LITE_HYBRID_BYTES - CUE_HYBRID_BYTES) * w * h, rel=1e-6)


def test_auto_takes_torch_for_an_image_lite_would_tile(tmp_path, demo_pair, cli, predictors):
    """--runtime auto runs lite while the image fits whole, torch once lite would need row bands (or would not fit):
    at the same budget lite's bands are 2.4x shorter and may lose context."""
    from stereo_unc.inference.memory_plan import estimate_memory
    from stereo_unc.inference.options import PredictOptions
    from stereo_unc.lite.select import lite_would_tile

    lp, rp = _write_pair(tmp_path, demo_pair)  # 300x200
    ref, lite = predictors
    gb = (estimate_memory(ref, 300, 200) + estimate_memory(lite, 300, 200)) / 2 / 2**30  # torch fits whole, lite not
    assert not lite_would_tile(lite, [lp], PredictOptions(out_dir=tmp_path, max_memory_gb=4.0))
    assert lite_would_tile(lite, [lp], PredictOptions(out_dir=tmp_path, max_memory_gb=gb))
    for budget, want in ((gb, "torch"), (4.0, "lite")):
        out = tmp_path / want
        rc, _, err = cli(["predict", str(lp), str(rp), "-o", str(out), "--threads", "1", "--max-memory", f"{budget}"])
        assert rc == 0, err
        side = json.loads((out / "moto_left.json").read_text())
        assert side["weights"]["runtime"] == want


def test_replacing_the_lite_table_keeps_the_tables_after_it_with_their_comments() -> None:
    import tomllib

    from stereo_unc.lite.export import replace_lite_table

    text = ('name = "x"\n[lite]\nopset = 17\n[lite.config]\nK = 20\n\n# the steps around the network\n'
            '[pipeline]\nclamp = true\n')
    out = replace_lite_table(text, '[lite]\nopset = 18\n')
    assert "# the steps around the network\n[pipeline]" in out
    assert tomllib.loads(out) == {"name": "x", "pipeline": {"clamp": True}, "lite": {"opset": 18}}
