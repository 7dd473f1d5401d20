import numpy as np
import pytest

from stereo_unc.inference.predictor import Predictor
from stereo_unc.inference.tiling import _weights, plan_bands, rows_for_budget, run_bands


def test_bands_cover_every_row_once_by_core():
    bands = plan_bands(300, 64, overlap=20)
    core = np.zeros(300, int)
    for b in bands:
        core[b.c0:b.c1] += 1
        assert b.y0 <= b.c0 < b.c1 <= b.y1 and b.c0 - b.y0 <= 20 and b.y1 - b.c1 <= 20
    assert (core == 1).all()


def test_blend_of_a_smooth_map_is_exact():
    h = 200
    full = np.linspace(0, 1, h)[:, None] * np.ones((1, 7))
    out = run_bands(lambda b: {"x": full[b.y0:b.y1]}, h, 48, overlap=16)
    assert np.allclose(out["x"], full, atol=1e-6)


def _blend_top_to_bottom(fn, height, rows, overlap, discrete):
    """The blend as it was before it ran in place: the reference for bit-identical results."""
    acc, wsum, best_w = {}, np.zeros(height), np.full(height, -1.0)
    for b in plan_bands(height, rows, overlap):
        maps, w, sl = fn(b), _weights(b, height, overlap), slice(b.y0, b.y1)
        take = w > best_w[sl]
        for k, a in maps.items():
            if k not in acc:
                acc[k] = np.zeros((height, *a.shape[1:]), dtype=a.dtype if k in discrete else np.float64)
            if k in discrete:
                acc[k][sl][take] = a[take]
            else:
                acc[k][sl] += a * w.reshape(-1, *([1] * (a.ndim - 1)))
        best_w[sl] = np.maximum(best_w[sl], w)
        wsum[sl] += w
    return {k: a if k in discrete else (a / wsum.reshape(-1, *([1] * (a.ndim - 1)))).astype(np.float32)
            for k, a in acc.items()}


@pytest.mark.parametrize("height,rows,overlap", [(300, 64, 40), (1000, 128, 192), (97, 16, 48), (64, 64, 48)])
def test_blend_is_bit_identical_to_top_to_bottom(height, rows, overlap):
    calls = []

    def fn(b):  # different values per band (as a network's are), a discrete map with ties, a trailing axis
        calls.append(b)
        r = np.random.default_rng(b.y0 * 7 + b.y1)
        n = b.y1 - b.y0
        return {"d": r.standard_normal((n, 9)).astype(np.float32), "v": r.uniform(0, 5, (n, 9, 2)).astype(np.float32),
                "components": r.integers(0, 3, (n, 9)).astype(np.int16)}

    got = run_bands(fn, height, rows, overlap, discrete=("components",))
    assert calls == plan_bands(height, rows, overlap)  # top to bottom, each band once
    ref = _blend_top_to_bottom(fn, height, rows, overlap, ("components",))
    assert set(got) == set(ref)
    for k in ref:
        assert got[k].dtype == ref[k].dtype and np.array_equal(got[k], ref[k]), k


def test_rows_for_budget():
    cost = lambda w, h: w * h  # noqa: E731
    assert rows_for_budget(100, 50, cost, 10_000) == 50
    r = rows_for_budget(100, 1000, cost, 30_000, overlap=20)
    assert r is not None and 100 * (r + 40) <= 30_000
    assert rows_for_budget(100, 1000, cost, 100, overlap=20) is None


@pytest.mark.parametrize("extra", [{}, {"sgbm_pad": True, "fill_features": True},
                                   {"sgbm_pad": True, "pad_untrusted": True, "fill_features": True,
                                    "border_features": True},
                                   {"sgbm_pad": True, "pad_untrusted": True, "fill_features": True,
                                    "border_features": True, "head_full": True},
                                   {"sgbm_pad": True, "pad_untrusted": True, "fill_features": True,
                                    "border_features": True, "unc_branch": True},
                                   {"sgbm_pad": True, "pad_untrusted": True, "fill_features": True,
                                    "border_features": True, "unc_branch": True, "unc_curve": True}],
                         ids=["first", "fill", "border", "head", "unc", "curve"])
def test_tiled_equals_untiled_within_tenth_of_a_pixel(tmp_path, extra):
    import torch

    from stereo_unc.data.synthetic import SynthConfig, render_pair
    from stereo_unc.io.checkpoint import FORMAT, save_atomic
    from stereo_unc.models.registry import create_model, model_config

    torch.manual_seed(0)
    model = create_model("hybrid-sgbm", {"K": 3, "width": 8, "levels": 3, **extra})
    torch.nn.init.normal_(model.refine.res_head.weight, std=1.0 if extra.get("unc_branch") else 0.5)  # a residual
    # that depends on context (the branch's modules take other random draws, so the refinement's features differ)
    if model.head is not None:
        torch.nn.init.normal_(model.head.net[-1].weight, std=0.1)
    if model.unc is not None:
        torch.nn.init.normal_(model.unc.mog_head[1].weight, std=0.1)
    save_atomic({"format": FORMAT, "model_name": "hybrid-sgbm", "model_config": model_config(model),
                 "state_dict": model.state_dict()}, tmp_path / "m.pt")
    s = render_pair(5, SynthConfig(height=224, width=160, max_disp=24.0))
    p = Predictor(str(tmp_path / "m.pt"))
    full = p.predict(s["left"], s["right"], max_disp=32)
    tiled = p.predict(s["left"], s["right"], max_disp=32, tile_rows=64)
    assert tiled.meta["tiling"]["bands"] == 4
    diff = np.abs(full.disparity - tiled.disparity)
    res = p.predict(s["left"], s["right"], max_disp=32)
    prior = "sgbm-pad" if extra else "sgbm"
    assert np.abs(res.disparity - Predictor(prior).predict(s["left"], s["right"], max_disp=32).disparity).mean() > 0.3
    assert diff.mean() <= 0.1
    assert np.abs(full.epistemic - tiled.epistemic).mean() <= 0.1 * np.abs(full.epistemic).mean()
    for k in ("pi", "epistemic_image", "aleatoric_image"):
        assert np.allclose(full.meta["summary"][k], tiled.meta["summary"][k], rtol=0.05), k


@pytest.mark.parametrize("rows", [48, 96])
def test_sgbm_ignores_tiling(rows, small_pair):
    left, right, _ = small_pair
    p = Predictor("sgbm")
    a = p.predict(left, right, max_disp=32)
    b = p.predict(left, right, max_disp=32, tile_rows=rows)
    assert np.array_equal(a.disparity, b.disparity)


def test_memory_plan_keeps_the_model_overlap_or_falls_back(tmp_path, monkeypatch):
    """check_memory: bands with the model's context when they fit; less context (never below the default)
    rather than a refusal when only a smaller overlap fits; the plan reaches the predictor's bands."""
    import cv2
    import torch

    from stereo_unc.inference import memory_plan as mp
    from stereo_unc.inference.options import PredictOptions
    from stereo_unc.inference.tiling import DEFAULT_OVERLAP
    from stereo_unc.io.checkpoint import FORMAT, save_atomic
    from stereo_unc.models.registry import create_model, model_config

    model = create_model("hybrid-sgbm", {"K": 3, "width": 8, "levels": 3, "unc_branch": True})
    save_atomic({"format": FORMAT, "model_name": "hybrid-sgbm", "model_config": model_config(model),
                 "state_dict": model.state_dict()}, tmp_path / "m.pt")
    p = Predictor(str(tmp_path / "m.pt"))
    assert p.tile_overlap == 192
    img = tmp_path / "l.png"
    cv2.imwrite(str(img), np.zeros((1000, 100, 3), np.uint8))
    monkeypatch.setattr(mp, "estimate_memory", lambda pr, w, h, *a, **k: w * h * 1000)  # 1 kB per pixel
    whole = mp.WHOLE_IMAGE_BYTES * 100 * 1000  # the image's own maps, beside every band (check_memory)
    opts = PredictOptions(out_dir=tmp_path, max_memory_gb=(100 * 600 * 1000 + whole) / 2**30)  # 600-row bands
    plan = mp.check_memory(p, img, opts)
    assert plan is not None and plan.overlap == 192 and plan.rows + 2 * 192 <= 600
    opts = PredictOptions(out_dir=tmp_path, max_memory_gb=(100 * 400 * 1000 + whole) / 2**30)  # 192 too wide
    plan = mp.check_memory(p, img, opts)
    assert plan is not None and DEFAULT_OVERLAP <= plan.overlap < 192 and plan.rows >= 64
    assert plan.rows + 2 * plan.overlap <= 400
    left = np.random.default_rng(0).integers(0, 255, (1000, 100, 3), dtype=np.uint8)
    with torch.no_grad():
        pred = p.predict(left, left, max_disp=16, tile_rows=plan.rows, tile_overlap=plan.overlap)
    assert pred.meta["tiling"]["overlap"] == plan.overlap


def test_balanced_rows_keep_the_band_count_and_even_out_the_bands():
    from stereo_unc.inference.tiling import balanced_rows, plan_bands

    for h, rows in [(1988, 976), (1988, 663), (1000, 300), (100, 64), (517, 500)]:
        b = balanced_rows(h, rows)
        assert b % 16 == 0 and b <= max(16, rows // 16 * 16)
        assert len(plan_bands(h, b)) == len(plan_bands(h, rows))
        cores = [x.c1 - x.c0 for x in plan_bands(h, b)]
        assert max(cores) - min(cores) < 16 * len(cores)
    assert balanced_rows(1988, 976) == 672  # 3 bands of 672, 672, 644 rather than 976, 976, 36
