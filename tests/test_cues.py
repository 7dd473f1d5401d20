"""Classical confidence cues, SGBM's left-right uncertainty, the cue head and its real-data fitting."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stereo_unc.classical.cues import LR_MISSING, N_BASE_CUES, lr_difference
from stereo_unc.models.cues import CueHead, cue_features, right_disparity, sgbm_lr_confidence


def test_lr_difference_consistent_shifted_and_outside():
    h, w = 4, 40
    dl = np.full((h, w), 5.0, np.float32)
    dr = np.full((h, w), 5.0, np.float32)
    lr = lr_difference(dl, dr)
    assert np.all(np.isnan(lr[:, :5]))  # x - d < 0: the match is outside the right view
    assert np.allclose(lr[:, 6:], 0.0)
    assert np.allclose(lr_difference(dl, dr + 2.0)[:, 6:], 2.0)
    dr_holes = dr.copy()
    dr_holes[:, 10] = np.nan
    lr_h = lr_difference(dl, dr_holes)
    assert np.isnan(lr_h[0, 15]) and np.isfinite(lr_h[0, 17])  # reads right column 10 / 12
    # fractional disparities interpolate between the two right-view columns
    dr_ramp = np.tile(np.arange(w, dtype=np.float32), (h, 1))
    frac = lr_difference(np.full((h, w), 2.5, np.float32), dr_ramp)
    assert frac[0, 20] == pytest.approx(abs(2.5 - 17.5))


def test_sgbm_lr_confidence_ranks_holes_above_kept_matches():
    raw = np.full((6, 30), 4.0, np.float32)
    raw[2:4, 10:20] = np.nan
    dr = np.full((6, 30), 4.0, np.float32)
    dr[:, 5] = 9.0  # one inconsistent column
    u = sgbm_lr_confidence(raw, dr)
    kept = np.isfinite(raw) & np.isfinite(lr_difference(raw, dr))
    assert u[~np.isfinite(raw)].min() > u[kept].max()
    assert u[0, 9] == pytest.approx(25.0)  # reads right column 5: |4 - 9|^2
    assert u[0, 20] == 0.0
    assert u[:, :4].min() >= (LR_MISSING + 1) ** 2  # outside the right view: no check possible


def test_right_disparity_of_a_shifted_pair(small_pair):
    left, right, gt = small_pair
    dr = right_disparity(left, right, 32)
    assert dr.shape == gt.shape and np.isfinite(dr).mean() > 0.3
    lr = lr_difference(np.where(np.isfinite(gt), gt, np.nan).astype(np.float32), dr)
    assert np.nanmedian(lr) < 1.0  # the GT is left-right consistent with SGBM's right view


def test_sgbm_weights_give_a_left_right_uncertainty(small_pair):
    from stereo_unc.inference.predictor import Predictor

    left, right, gt = small_pair
    pred = Predictor("sgbm").predict(left, right, max_disp=32)
    assert pred.aleatoric is not None and pred.aleatoric.shape == gt.shape
    assert np.all(pred.epistemic == 0)
    holes = ~pred.valid
    if holes.any():
        assert pred.aleatoric[holes].min() > pred.aleatoric[pred.valid].max() - 1e-6 or \
            pred.aleatoric[holes].min() >= (LR_MISSING + 1) ** 2
    assert "left-right" in pred.meta["uncertainty"]


def test_cue_features_and_head_shapes():
    n, h, w = 1, 20, 36
    g = torch.Generator().manual_seed(0)
    left = torch.rand(n, 3, h, w, generator=g)
    d0 = torch.rand(n, 1, h, w, generator=g) * 8
    valid = (torch.rand(n, 1, h, w, generator=g) > 0.2).float()
    dr = torch.rand(n, 1, h, w, generator=g) * 8
    dr[..., 3] = float("nan")
    at = torch.rand(n, 10, h, w, generator=g)
    cues = cue_features(left, d0, valid, d0 + 0.5, dr, at, torch.zeros(n, 1, h, w))
    assert cues.shape == (n, N_BASE_CUES + 10, h, w) and torch.isfinite(cues).all()
    assert cues.abs().max() < 20
    out = CueHead(cues.shape[1], 3)(cues)
    assert out.shape == (n, 12, h, w)


def test_cue_model_keeps_gamma_and_replaces_the_uncertainty(small_pair):
    from stereo_unc.models.registry import create_model

    torch.manual_seed(0)
    base = {"K": 3, "width": 8, "levels": 3, "unc_branch": True, "alpha_min": 2.0}
    src = create_model("hybrid-sgbm", base).eval()
    cue = create_model("hybrid-sgbm", {**base, "cue_head": True}).eval()
    missing, unexpected = cue.load_state_dict(src.state_dict(), strict=False)
    assert not unexpected and missing and all(k.startswith("cue.") for k in missing)
    left, right, _ = small_pair
    lt = torch.from_numpy(left).permute(2, 0, 1)[None].float() / 255
    rt = torch.from_numpy(right).permute(2, 0, 1)[None].float() / 255
    with torch.no_grad():
        a, b = src(lt, rt, max_disp=32), cue(lt, rt, max_disp=32)
    assert torch.equal(a["disp"], b["disp"])
    assert not torch.allclose(a["mog_raw"][..., 1:], b["mog_raw"][..., 1:])


@pytest.mark.parametrize("blend", [False, True])
def test_cue_model_inference_path_equals_the_training_path(small_pair, blend):
    """No-grad inference builds the branch's log variance row chunk by row chunk from the 1/2-resolution head
    and writes gamma into the upsampled head output; with gradients on, the plain full-resolution path runs.
    Both give the same outputs."""
    from stereo_unc.models.registry import create_model

    torch.manual_seed(1)
    cfg = {"K": 3, "width": 8, "levels": 3, "unc_branch": True, "alpha_min": 2.0, "cue_head": True,
           "cue_blend": blend}
    model = create_model("hybrid-sgbm", cfg).eval()
    with torch.no_grad():  # a blend weight that is not ~0.95 everywhere
        model.cue.net[-1].weight.normal_(0, 0.3)
    left, right, _ = small_pair
    lt = torch.from_numpy(left).permute(2, 0, 1)[None].float() / 255
    rt = torch.from_numpy(right).permute(2, 0, 1)[None].float() / 255
    with torch.no_grad():
        fast = model(lt, rt, max_disp=32)
    slow = model(lt, rt, max_disp=32)
    torch.testing.assert_close(fast["disp"], slow["disp"].detach(), rtol=0, atol=1e-5)
    torch.testing.assert_close(fast["mog_raw"], slow["mog_raw"].detach(), rtol=1e-5, atol=1e-5)


def test_branch_log_variance_in_row_chunks_equals_the_whole_map():
    """The torch model's branch log variance (numpy, per image, row chunk by row chunk from the 1/2-resolution
    head) equals the log total variance of the whole upsampled map."""
    import torch.nn.functional as F

    from stereo_unc import mogel
    from stereo_unc.models.hybrid import branch_log_variance

    g = torch.Generator().manual_seed(2)
    half = torch.randn(2, 4 * 3, 40, 16, generator=g) * 2
    m = mogel.pixel_moments(F.interpolate(half, size=(80, 32), mode="bilinear", align_corners=False), 3,
                            alpha_min=2.0)
    whole = torch.log(m.aleatoric + m.epistemic + 1e-6).unsqueeze(1)
    torch.testing.assert_close(branch_log_variance(half, 3, 2.0, (80, 32)), whole, rtol=0, atol=1e-5)
    torch.testing.assert_close(branch_log_variance(half, 3, 2.0, (80, 32), (75, 30)), whole[..., :75, :30],
                               rtol=0, atol=1e-5)
    with pytest.raises(ValueError):
        branch_log_variance(half, 3, 2.0, (81, 32))


@pytest.mark.parametrize("tail,alpha_min", [(1.0, 1.0), (0.7, 2.0)])
def test_predictor_moment_maps_in_row_chunks_equal_moments(tail, alpha_min, monkeypatch):
    """Predictor._moment_maps (stereo_unc.mogel_maps, chunk_rows rows at a time) against mogel.moments on the whole map,
    core rows included (the sums behind the image-level summary); with the tail calibration too."""
    from stereo_unc import mogel, mogel_maps
    from stereo_unc.inference.predictor import Predictor

    p = Predictor.__new__(Predictor)
    p.K, p.calibration_scale, p.calibration_power, p.calibration_tail = 4, 1.2, 0.0, tail
    g = torch.Generator().manual_seed(5)
    w = 9
    monkeypatch.setattr(mogel_maps, "CHUNK_VALUES", 4 * 4 * w * 16)  # 16 rows a chunk: the core spans chunks
    assert mogel_maps.chunk_rows(4, w) == 16
    h = 16 * 8 + 11
    nchw = torch.randn(1, 1 + 4 * 4, h, w, generator=g, dtype=torch.float32) * 2
    sums: dict = {}
    chw = nchw[0, 1:].numpy()
    maps = p._moment_maps(lambda r0, r1: chw[:, r0:r1], h, w, (5, h - 20), sums, alpha_min)
    floored = nchw.clone()
    floored[:, 1 + 8 : 1 + 12] = mogel.alpha_floor_raw(nchw[:, 1 + 8 : 1 + 12], alpha_min)
    raw = floored.permute(0, 2, 3, 1)[0]
    ref = mogel.moments(mogel.rescale(mogel.activate(raw, 4), 1.2, tail=tail))
    # float32 maps against torch's mixture on the whole map: round-off only (measured <= 3e-6 relative)
    np.testing.assert_allclose(maps["aleatoric"], ref.aleatoric.numpy(), rtol=1e-5)
    np.testing.assert_allclose(maps["epistemic"], ref.epistemic.numpy(), rtol=1e-5)
    np.testing.assert_array_equal(maps["components"], ref.component.numpy())
    core = mogel.activate(raw[5 : h - 20].double(), 4)  # the sums are float64 over float32 maps
    np.testing.assert_allclose(sums["p"], core.p.reshape(-1, 4).sum(0).numpy(), rtol=1e-6)
    np.testing.assert_allclose(sums["ent"][0], float(-(core.p * core.log_p).sum()), rtol=1e-6)
    assert sums["n"][0] == (h - 25) * w


def _toy_scene(seed: int, kind: str):
    """A cached scene whose error is large exactly where cue channel 0 is high."""
    from stereo_unc.training.cue_fit import CachedScene

    rng = np.random.default_rng(seed)
    h, w, c = 48, 64, N_BASE_CUES + 10
    cues = rng.normal(0, 0.3, (c, h, w)).astype(np.float32)
    bad = np.zeros((h, w), bool)
    for _ in range(6):
        y, x = rng.integers(0, h - 8), rng.integers(0, w - 8)
        bad[y : y + 8, x : x + 8] = True
    cues[0] = np.where(bad, 1.5, 0.0)
    gamma = rng.uniform(5, 30, (h, w)).astype(np.float32)
    err = np.where(bad, rng.normal(0, 6, (h, w)), rng.normal(0, 0.3, (h, w)))
    return CachedScene(kind, f"toy{seed}", cues.astype(np.float16), gamma, (gamma + err).astype(np.float32))


def test_fit_learns_a_cue_that_predicts_the_error():
    from stereo_unc.training.cue_fit import FitConfig, fit, score

    train = [_toy_scene(i, k) for i, k in ((0, "kitti"), (1, "middlebury"), (2, "kitti"), (3, "middlebury"))]
    val = [_toy_scene(9, "kitti"), _toy_scene(10, "middlebury")]
    cfg = FitConfig(K=2, width=8, steps=200, batch=2, crop_h=48, crop_w=64, lr=1e-2, val_every=100)
    torch.manual_seed(cfg.seed)
    def rho(sc: dict) -> float:
        return float(np.mean([m["spearman"] for m in sc["mean"].values()]))

    untrained = rho(score(CueHead(train[0].cues.shape[0], cfg.K, cfg.width), val, cfg.K, cfg.alpha_min))
    head, info = fit(train, val, cfg, log=lambda _m: None)
    sc = score(head, val, cfg.K, cfg.alpha_min)
    # the cue alone ranks the errors at Spearman 0.54 (the oracle of this toy); an untrained head near 0
    assert rho(sc) > 0.28 and rho(sc) > untrained + 0.1, (untrained, sc["mean"])
    assert info["best_step"] in (100, 200) and sc["selection"] == pytest.approx(info["best_selection"])


def test_fit_from_a_head_keeps_it_unless_training_beats_it():
    """``init``: the starting head is scored as step 0; with no steps it comes back unchanged, and the comparator
    end needs the cached comparator disparity."""
    from stereo_unc.training.cue_fit import FitConfig, alt_of, fit

    train = [_toy_scene(0, "kitti"), _toy_scene(1, "middlebury")]
    val = [_toy_scene(9, "kitti"), _toy_scene(10, "middlebury")]
    cfg = FitConfig(K=2, width=8, steps=0, batch=2, crop_h=48, crop_w=64)
    start = CueHead(train[0].cues.shape[0], cfg.K, cfg.width).state_dict()
    head, info = fit(train, val, cfg, log=lambda _m: None, init=start)
    assert info["best_step"] == 0 and info["history"][0]["step"] == 0
    assert all(torch.equal(v, start[k]) for k, v in head.state_dict().items())
    with pytest.raises(ValueError, match="comparator"):
        alt_of(train[0], "comparator")
    train[0].comp = np.ones_like(train[0].gamma)
    assert alt_of(train[0], "comparator") is train[0].comp


def test_fit_with_a_teacher_keeps_its_disparity_and_refits_the_uncertainty():
    """``teacher``: the new head's final disparity follows the teacher's (here a constant weight w = 0.27 between
    SGBM's end and gamma), not the GT (at gamma), while its variance still learns where the errors are."""
    from stereo_unc.training.cue_fit import CUE_VALID, FitConfig, fit, predict_head, score

    def with_prior(s):
        s.d0 = (s.gamma + 4.0).astype(np.float32)
        s.cues[CUE_VALID] = 1.0  # every SGBM match kept: the blend's other end is d0 itself
        return s

    train = [with_prior(_toy_scene(i, k)) for i, k in ((0, "kitti"), (1, "middlebury"))]
    val = [with_prior(_toy_scene(9, "kitti")), with_prior(_toy_scene(10, "middlebury"))]
    cfg = FitConfig(K=2, width=8, steps=200, batch=2, crop_h=48, crop_w=64, lr=1e-2, val_every=100, blend=True)
    teacher = CueHead(train[0].cues.shape[0], cfg.K, cfg.width, blend=True)
    with torch.no_grad():
        teacher.net[-1].weight[-1].zero_()
        teacher.net[-1].bias[-1] = -1.0
    torch.manual_seed(0)
    head, _ = fit(train, val, cfg, log=lambda _m: None, teacher=teacher)
    for s in val:
        _, d = predict_head(head, s, cfg.K, cfg.alpha_min)
        want = s.d0 + torch.sigmoid(torch.tensor(-1.0)).item() * (s.gamma - s.d0)
        assert np.abs(d - want).mean() < 0.4, np.abs(d - want).mean()  # untaught: sigmoid(3) -> 2.7 px off
    assert float(np.mean([m["spearman"] for m in score(head, val, cfg.K, cfg.alpha_min)["mean"].values()])) > 0.2
    with pytest.raises(ValueError, match="blend"):
        fit(train, val, FitConfig(K=2, width=8, steps=1), log=lambda _m: None, teacher=teacher)


def test_range_estimate_flags_noise_and_keeps_textured_pairs():
    from stereo_unc.data.synthetic import SynthConfig, render_pair
    from stereo_unc.inference.predictor import estimate_range

    s = render_pair(3, SynthConfig(height=256, width=512, max_disp=48.0))
    big, gt = [s["left"], s["right"]], s["disp"]
    est = estimate_range(*big)
    assert not est.doubt and est.max_disp >= np.nanmax(np.where(np.isfinite(gt), gt, np.nan))
    rng = np.random.default_rng(0)
    dark = [np.clip(np.round(x * 0.01 + rng.normal(0, 2, x.shape)), 0, 255).astype(np.uint8) for x in big]
    est_dark = estimate_range(*dark)
    assert est_dark.max_disp <= 192 and est_dark.max_disp <= int(0.4 * big[0].shape[1]) + 16
    assert est_dark.doubt, est_dark


def test_outputs_never_leave_the_searched_range():
    from stereo_unc.inference.predictor import Prediction, _keep_in_range

    d = np.array([[10.0, 70.0, 63.0]], np.float32)
    p = Prediction(disparity=d.copy(), aleatoric=np.ones_like(d), epistemic=np.ones_like(d))
    _keep_in_range(p, 64, doubt=False)
    assert p.disparity.max() <= 64 and p.disparity[0, 0] == 10
    assert p.epistemic[0, 1] >= (6 + 8) ** 2 and p.epistemic[0, 0] == 1 and p.epistemic[0, 2] == 1
    q = Prediction(disparity=d.copy(), aleatoric=np.ones_like(d), epistemic=np.ones_like(d))
    _keep_in_range(q, 64, doubt=True)
    assert q.epistemic[0, 2] >= 64  # top eighth of a doubtful range
    assert q.meta["range_guard"]["clamped_pixels"] == 1


def test_variances_stay_within_what_the_searched_range_allows():
    """Popoviciu: nothing on [0, md] has a variance above md^2 / 4; the bound keeps the ranking and the
    aleatoric / epistemic ratio, leaves small variances nearly alone, and stands aside when the range is doubted."""
    from stereo_unc.inference.prediction import Prediction, _bound_variance

    v = np.array([[0.5, 10.0, 100.0, 1e3, 1e5, 1e8]], np.float32)
    p = Prediction(disparity=np.ones_like(v), aleatoric=0.25 * v, epistemic=0.75 * v)
    _bound_variance(p, 64, doubt=False)
    c = 64 * 64 / 4
    t = p.total
    assert (t < c).all() and (t <= v).all() and (t >= np.minimum(v, c) / 2).all()
    assert (np.diff(t[0]) > 0).all()  # ranking kept
    np.testing.assert_allclose(p.aleatoric / t, 0.25, rtol=1e-5)
    assert abs(t[0, 0] - 0.5) / 0.5 < 1e-3 and abs(t[0, 2] - 100) / 100 < 0.1  # V <= c / 9: within 10 %
    assert p.meta["variance_bound"] == {"max_px2": c, "above_quarter_px": 3}
    inf = np.array([[np.inf, 1.0, np.inf]], np.float32)
    r = Prediction(disparity=np.ones_like(inf), aleatoric=inf.copy(), epistemic=np.array([[1, np.inf, np.inf]],
                                                                                        np.float32))
    _bound_variance(r, 64, doubt=False)  # infinite variances become the bound itself
    np.testing.assert_allclose(r.total, c, rtol=1e-6)
    assert np.isfinite(r.aleatoric).all() and np.isfinite(r.epistemic).all()
    q = Prediction(disparity=np.ones_like(v), aleatoric=0.25 * v, epistemic=0.75 * v)
    _bound_variance(q, 64, doubt=True)
    assert np.array_equal(q.total, v) and q.meta["variance_bound"]["max_px2"] is None


def test_predict_reports_bounded_variances(small_pair):
    from stereo_unc.inference.predictor import Predictor

    left, right, _ = small_pair
    pr = Predictor("default", threads=1)
    pred = pr.predict(left, right, max_disp=32)
    assert float(pred.total.max()) < 32 * 32 / 4 == pred.meta["variance_bound"]["max_px2"]
    half = pr.predict(left, right, max_disp=32, scale=0.5)  # 16 levels at half size, maps in input px^2
    assert float(half.total.max()) < half.meta["variance_bound"]["max_px2"] == 16 * 16 / 4 * 4
    assert half.meta["range_guard"]["max_disp"] == 32 == half.meta["max_disp"]


def test_exported_cue_weights_load_and_predict(tmp_path, small_pair):
    from stereo_unc.inference.predictor import Predictor
    from stereo_unc.training.cue_fit import SOURCE, export
    from stereo_unc.weights import load_weights

    torch.manual_seed(0)
    src = load_weights(SOURCE).model
    head = CueHead(N_BASE_CUES + 2 * src.cfg.radius + 2, src.cfg.K, 8, blend=True)
    out = tmp_path / "cue.pt"
    export(SOURCE, head, out, 1.3, {"note": "test"})
    lw = load_weights(str(out))
    assert lw.model.cfg.cue_head and lw.model.cfg.cue_blend and lw.model.cfg.calibration_scale == 1.3
    left, right, _ = small_pair
    a = Predictor(SOURCE).predict(left, right, max_disp=32)
    b = Predictor(str(out)).predict(left, right, max_disp=32)
    # an untrained blend head starts at sigmoid(3) of the way from the prior to the source's gamma
    assert np.abs(b.disparity - a.disparity).mean() < 0.2
    assert np.isfinite(b.epistemic).all() and b.meta["predictor"]["calibration_scale"] == 1.3


@pytest.mark.parametrize("blend", [False, True])
def test_predictor_half_resolution_path_equals_the_full_map(small_pair, blend):
    """The predictor runs a cue-head model through stereo_unc.cue_hybrid.forward (the numpy forward both runtimes
    run, with the model's conv stacks; parameters at 1/2 resolution, upsampled row chunk by row chunk into the
    moments); the model's own differentiable forward (full-resolution ``mog_raw``) gives the same maps and
    parameters. Odd image sizes (the head's 1/2 resolution is then not exactly half)."""
    from stereo_unc.inference.predictor import Predictor
    from stereo_unc.models.registry import create_model
    from stereo_unc.weights import LoadedWeights

    torch.manual_seed(2)
    cfg = {"K": 3, "width": 8, "levels": 3, "unc_branch": True, "alpha_min": 2.0, "cue_head": True,
           "cue_blend": blend}
    model = create_model("hybrid-sgbm", cfg).eval()
    with torch.no_grad():
        for prm in model.cue.parameters():
            prm.add_(torch.randn_like(prm) * 0.2)
    left, right, _ = small_pair
    left, right = np.ascontiguousarray(left[:-1, :-3]), np.ascontiguousarray(right[:-1, :-3])
    pred = Predictor(loaded=LoadedWeights(model, "t", "", "t"))
    assert pred.numpy_forward
    half = pred.predict(left, right, max_disp=32, keep_params=True)

    class Full(Predictor):
        def forward(self, *a, **k):  # the model's own full-resolution output
            return api.forward(self.model, *a[:2], max_disp=a[2], prior_disp=a[3][0], prior_valid=a[3][1],
                               prior_right=a[3][2])

    from stereo_unc.models import api

    full = Full(loaded=LoadedWeights(model, "t", "", "t")).predict(left, right, max_disp=32, keep_params=True)
    np.testing.assert_allclose(half.disparity, full.disparity, rtol=0, atol=1e-5)
    np.testing.assert_allclose(half.aleatoric, full.aleatoric, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(half.epistemic, full.epistemic, rtol=1e-4, atol=1e-6)
    assert (half.components != full.components).mean() < 1e-3  # ties may flip at float rounding
    for f in ("p", "nu", "alpha", "beta", "gamma"):
        torch.testing.assert_close(getattr(half.params, f), getattr(full.params, f), rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("alt", ["comparator", "kept"])
def test_a_blend_that_falls_back_gives_the_comparator_exactly(small_pair, alt):
    """cue_alt = "comparator": where the head's weight is ~0 the output is what ``--weights sgbm`` outputs, also
    on a dark pair that the model sees brightened (the comparator runs on the pair as given). With "kept" (the
    model's own gained, padded SGBM) it is not."""
    from stereo_unc.inference.predictor import Predictor
    from stereo_unc.models.registry import create_model
    from stereo_unc.weights import LoadedWeights

    torch.manual_seed(0)
    cfg = {"K": 3, "width": 8, "levels": 3, "unc_branch": True, "alpha_min": 2.0, "cue_head": True,
           "cue_blend": True, "sgbm_pad": True, "pad_untrusted": True, "cue_alt": alt}
    model = create_model("hybrid-sgbm", cfg).eval()
    with torch.no_grad():
        model.cue.net[-1].weight[-1].zero_()
        model.cue.net[-1].bias[-1] = -60.0  # w = sigmoid(-60): the blend's other end everywhere
    left, right, _ = small_pair
    dark_l, dark_r = (np.clip(np.rint(x * 0.2), 0, 255).astype(np.uint8) for x in (left, right))
    pred = Predictor(loaded=LoadedWeights(model, "t", "", "t"))
    assert pred.needs_comparator == (alt == "comparator")
    got = pred.predict(dark_l, dark_r, max_disp=32)
    assert got.meta["exposure"]["applied"]
    ref = Predictor("sgbm").predict(dark_l, dark_r, max_disp=32).disparity
    if alt == "comparator":
        np.testing.assert_allclose(got.disparity, ref, rtol=0, atol=1e-5)
    else:
        assert np.abs(got.disparity - ref).max() > 0.5


def test_calibration_from_a_cache_sees_what_the_predictor_gives(tmp_path, small_pair):
    """real_calibration --cache: the cue head on cached clean train scenes gives the predictor's own uncalibrated
    parameters (the cache keeps the cues in float16), and corrupted copies ("@" in the name) are left out."""
    from stereo_unc.inference.predictor import Predictor
    from stereo_unc.training.cue_fit import SOURCE, cache_scene, cue_model, export, save_cached
    from stereo_unc.training.real_calibration import collect_cached
    from stereo_unc.weights import LoadedWeights, load_weights

    left, right, gt = small_pair
    gt = np.where(np.arange(gt.shape[1])[None] % 7 == 0, np.inf, gt).astype(np.float32)
    torch.manual_seed(0)
    src = load_weights(SOURCE).model
    w = str(tmp_path / "cue.pt")
    export(SOURCE, CueHead(N_BASE_CUES + 2 * src.cfg.radius + 2, src.cfg.K, 8, blend=True), w, 1.0, {})
    cacher = Predictor(loaded=LoadedWeights(cue_model(SOURCE)[0], "cue-cache", "", SOURCE))  # as build_cache
    save_cached(cache_scene(cacher, left, right, gt, 32, "kitti", "toy"), tmp_path / "train" / "kitti-toy.npz")
    save_cached(cache_scene(cacher, left, right, gt, 32, "kitti", "toy@noise-3"),
                tmp_path / "train" / "kitti-toy@noise-3.npz")
    pr = Predictor(w)
    pr.calibration_scale, pr.calibration_power, pr.calibration_tail = 1.0, 0.0, 1.0
    params, y, kinds, names = collect_cached(w, tmp_path, per_scene=400)
    assert names == ["kitti/toy"] and len(y) == 400 and set(kinds) == {"kitti"}
    params, y, _, _ = collect_cached(w, tmp_path, per_scene=10**6)  # every GT pixel, in raster order
    ref = pr.predict(left, right, max_disp=32, keep_params=True).params
    assert ref is not None
    ok = np.flatnonzero(np.isfinite(gt).ravel())
    np.testing.assert_array_equal(y.numpy(), gt.ravel()[ok])
    for f in ("gamma", "p", "nu", "alpha", "beta"):
        full = getattr(ref, f).reshape(-1, getattr(ref, f).shape[-1])[ok]
        err = (getattr(params, f) - full).abs() / (full.abs() + 1e-2)
        assert float(err.median()) < 2e-3 and float(err.max()) < 0.1, (f, float(err.median()), float(err.max()))


def test_real_calibration_collects_the_raw_distribution_of_calibrated_weights(monkeypatch, small_pair):
    """The default carries a scale, power and tail; collect() must see the network's own distribution (alpha at
    or above alpha_min = 2, not tail x 2), or refitting the default's recipe refuses every tail."""
    from stereo_unc.training import realdev
    from stereo_unc.training.real_calibration import collect

    left, right, gt = small_pair

    class Fake:
        kind, name = "kitti", "toy"

        def load(self):
            return left, right, gt.astype(np.float32)

    monkeypatch.setattr(realdev, "split", lambda root: {"train": [Fake()], "val": []})
    params, y, kinds, names = collect("default", "unused", per_scene=500)
    assert names == ["kitti/toy"] and len(y) == 500
    assert float(params.alpha.min()) >= 2.0 - 1e-4


def test_cache_range_is_the_benchmarks_and_automatic_for_rescaled_copies():
    from stereo_unc.training.cue_fit import cache_range

    assert cache_range("kitti", None) == 192 and cache_range("kitti", "dark:3") == 192
    assert cache_range("kitti", "scale:0.5") is None and cache_range("middlebury", None) is None
