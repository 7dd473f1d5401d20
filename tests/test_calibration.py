"""Post-hoc calibration: mogel.rescale and calibration.fit_scale."""

import math

import numpy as np
import pytest
import torch

from stereo_unc import mogel
from stereo_unc.calibration import coverage_from_pit, fit_scale
from stereo_unc.errors import OptionError


def _params(n=4000, K=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    raw = torch.randn(n, 1 + 4 * K, generator=g, dtype=torch.float64)
    raw[:, 0] = 0.0
    raw[:, 1 + 2 * K:1 + 3 * K] += 2.0  # alpha well above 1
    return mogel.activate(raw, K)


def test_rescale_scales_variances_and_intervals():
    p = _params(50)
    q = mogel.rescale(p, 3.0)
    m0, m1 = mogel.moments(p), mogel.moments(q)
    assert torch.allclose(m1.aleatoric, 9 * m0.aleatoric) and torch.allclose(m1.epistemic, 9 * m0.epistemic)
    lo0, hi0 = mogel.interval(p, 0.9)
    lo1, hi1 = mogel.interval(q, 0.9)
    assert torch.allclose(hi1 - lo1, 3 * (hi0 - lo0), rtol=1e-6)
    y = torch.linspace(-2, 2, 50, dtype=torch.float64)
    assert torch.allclose(mogel.mixture_cdf(q, 3 * y), mogel.mixture_cdf(p, y), atol=1e-10)
    assert mogel.rescale(p, 1.0) is p
    for bad in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(OptionError):
            mogel.rescale(p, bad)


def _sample(p: mogel.MoGParams, seed: int) -> torch.Tensor:
    """Draws from each target's Student-t mixture."""
    rng = np.random.default_rng(seed)
    pk = p.p.numpy()
    k = np.array([rng.choice(pk.shape[1], p=row / row.sum()) for row in pk])
    idx = np.arange(len(k))
    t = rng.standard_t(p.df().numpy()[idx, k])
    return p.gamma[:, 0] + torch.from_numpy(t) * p.scale()[idx, k]


def test_fit_recovers_a_known_miscalibration():
    p = _params()
    y = _sample(p, 1) * 2.5  # the truth is 2.5x wider than the prediction
    cal = fit_scale(p, y)
    assert cal.scale == pytest.approx(2.5, rel=0.08)
    assert cal.before[0.68] < 0.5 and cal.before[0.95] < 0.85
    assert abs(cal.after[0.68] - 0.68) < 0.02 and abs(cal.after[0.95] - 0.95) < 0.02
    # and a calibrated one stays put
    assert fit_scale(p, _sample(p, 2)).scale == pytest.approx(1.0, rel=0.08)


def test_fit_ignores_non_finite_targets_and_rejects_empty():
    p = _params(200)
    y = _sample(p, 3)
    y2 = y.clone()
    y2[::3] = float("nan")
    keep = torch.isfinite(y2)
    sub = mogel.MoGParams(**{f: getattr(p, f)[keep] for f in ("logits", "p", "gamma", "nu", "alpha", "beta")})
    assert fit_scale(p, y2).scale == fit_scale(sub, y[keep]).scale
    with pytest.raises(OptionError):
        fit_scale(p, torch.full_like(y, float("nan")))


def test_coverage_from_pit():
    u = np.array([0.5, 0.6, 0.9, 0.01])
    assert coverage_from_pit(u, 0.5) == 0.5
    assert coverage_from_pit(u, 0.99) == 1.0


def test_predictor_applies_the_scale(tmp_path, small_pair):
    from stereo_unc.inference.predictor import Predictor
    from stereo_unc.io.checkpoint import FORMAT, save_atomic
    from stereo_unc.models.registry import create_model

    torch.manual_seed(0)
    m = create_model("hybrid-sgbm", {"K": 3, "width": 8, "levels": 3})
    paths = []
    for s in (1.0, 2.0):
        path = tmp_path / f"s{s}.pt"
        save_atomic({"format": FORMAT, "model_name": "hybrid-sgbm",
                     "model_config": dict(m.cfg.to_dict(), calibration_scale=s), "state_dict": m.state_dict()}, path)
        paths.append(path)
    left, right, _ = small_pair
    a, b = (Predictor(str(p), threads=1).predict(left, right, max_disp=32) for p in paths)
    assert np.array_equal(a.disparity, b.disparity)

    def unbounded(pred, v):  # undo the range bound V c / (V + c) of prediction._bound_variance
        c = pred.meta["variance_bound"]["max_px2"]
        f = c / (c - (pred.aleatoric.astype(np.float64) + pred.epistemic))  # = (V + c) / c, >= 1
        return v * f

    np.testing.assert_allclose(unbounded(b, b.aleatoric), 4 * unbounded(a, a.aleatoric), rtol=1e-4)
    np.testing.assert_allclose(unbounded(b, b.epistemic), 4 * unbounded(a, a.epistemic), rtol=1e-4)
    assert Predictor(str(paths[1]), threads=1).describe()["calibration_scale"] == 2.0


def test_fit_scale_power_brings_two_kinds_of_scene_to_nominal() -> None:
    """Targets whose true spread grows like V^0.7 (not V^0.5, as the model says): one scale leaves the group of
    small variances and the group of large ones on opposite sides of nominal; scale * V^power fixes both."""
    from stereo_unc.calibration import fit_scale_power

    rng = np.random.default_rng(0)
    n, K = 6000, 2  # noqa: N806
    groups = np.array(["a"] * (n // 2) + ["b"] * (n // 2))
    beta = torch.from_numpy(np.where(groups == "a", 0.5, 20.0)[:, None].repeat(K, 1))
    params = mogel.MoGParams(logits=torch.zeros(n, K, dtype=torch.float64),
                             p=torch.full((n, K), 0.5, dtype=torch.float64),
                             gamma=torch.zeros(n, 1, dtype=torch.float64),
                             nu=torch.full((n, K), 1.0, dtype=torch.float64),
                             alpha=torch.full((n, K), 200.0, dtype=torch.float64), beta=beta)
    v = mogel.moments(params).total.numpy()
    y = torch.from_numpy(rng.standard_normal(n) * v**0.7)
    cal = fit_scale_power(params, y, groups, powers=(0.0, 0.1, 0.2, 0.3))
    assert cal.power == pytest.approx(0.2)
    assert all(abs(c - q) < 0.03 for g in ("a", "b") for q, c in cal.after[g].items())
    assert cal.search[0.0] > 0.1 > cal.search[0.2]


def test_fit_scale_power_finds_heavier_tails() -> None:
    """Targets drawn from a Student-t with 3 degrees of freedom while the model says 6 (alpha = 3): no scale
    brings both 68 % and 95 % to nominal, the tail factor 0.5 does; a tail that leaves t alpha <= 1 is refused."""
    from stereo_unc.calibration import fit_scale_power

    rng = np.random.default_rng(1)
    n, K = 20000, 1  # noqa: N806
    f64 = torch.float64
    params = mogel.MoGParams(logits=torch.zeros(n, K, dtype=f64), p=torch.ones(n, K, dtype=f64),
                             gamma=torch.zeros(n, 1, dtype=f64), nu=torch.full((n, K), 1.0, dtype=f64),
                             alpha=torch.full((n, K), 3.0, dtype=f64),
                             beta=torch.full((n, K), 1.5, dtype=f64))  # Student-t scale 1
    y = torch.from_numpy(rng.standard_t(3.0, n))
    groups = np.array(["a"] * n)
    one = fit_scale_power(params, y, groups, powers=(0.0,))
    cal = fit_scale_power(params, y, groups, powers=(0.0,), tails=(0.5, 0.75, 1.0))
    assert cal.tail == pytest.approx(0.5) and cal.scale == pytest.approx(1.0, rel=0.05)
    assert max(abs(c - q) for q, c in cal.after["a"].items()) < 0.01
    assert max(abs(c - q) for q, c in one.after["a"].items()) > 0.01
    assert cal.to_dict()["worst_error_by_tail_power"]["0.5/0"] < cal.to_dict()["worst_error_by_tail_power"]["1/0"]
    with pytest.raises(OptionError):
        fit_scale_power(params, y, groups, powers=(0.0,), tails=(0.3,))


def test_critical_scales_give_the_coverage_of_the_mixture_cdf() -> None:
    """fit_scale_power's fast path: each target's critical scale |y - gamma| / (V^power H(q)) decides the same
    inside / outside as the mixture CDF itself (calibration._PIT) at every scale, power and tail tried."""
    from stereo_unc.calibration import _PIT, LEVELS, _Critical, coverage_from_pit, half_widths

    p = _params(3000, K=4, seed=3)
    y = _sample(p, 4) * 1.7 + 0.05
    groups = np.array(["a", "b", "c"] * 1000)
    masks = {g: groups == g for g in ("a", "b", "c")}
    r = (y - p.gamma[:, 0]).abs().numpy()
    v = mogel.total_variance(p).reshape(-1).numpy()
    for tail in (1.0, 0.7):
        h = half_widths(p, LEVELS, tail)
        for power in (0.0, 0.3):
            crit, pit = _Critical(r, v, h, power, masks, LEVELS), _PIT(p, y, power, tail)
            for s in (0.4, 1.0, 1.7, 3.1):
                u = pit(s)
                fast = crit(s)
                for g, m in masks.items():
                    for q in LEVELS:
                        # equal up to targets within the bisection's tolerance of the interval's edge
                        assert abs(fast[g][q] - coverage_from_pit(u[m], q)) <= 1.0 / m.sum() + 1e-12, (tail, power, s)


def test_image_scale_is_the_scale_times_the_texture_factor() -> None:
    """mogel_maps.image_texture is the mean |horizontal luma step|; image_scale multiplies the record's scale by
    (max(T, floor) / TEXTURE_REF)^c, is the scale itself at c = 0, and refuses a bad power or a missing texture."""
    from stereo_unc.mogel_maps import TEXTURE_FLOOR, TEXTURE_REF, image_scale, image_texture, texture_factor

    stripes = np.zeros((5, 8), np.uint8)
    stripes[:, 1::2] = 10  # every horizontal step is 10 grey levels
    assert image_texture(stripes) == pytest.approx(10.0)
    rgb = np.repeat(stripes[..., None], 3, axis=2)
    assert image_texture(rgb) == pytest.approx(10.0)
    assert image_texture(np.full((4, 6, 3), 77, np.uint8)) == 0.0
    assert image_scale(1.3, 0.0, None) == 1.3
    assert image_scale(1.3, -0.5, TEXTURE_REF) == pytest.approx(1.3)
    assert image_scale(1.0, -0.5, 4 * TEXTURE_REF) == pytest.approx(0.5)
    assert image_scale(2.0, 0.25, 0.0) == pytest.approx(2.0 * (TEXTURE_FLOOR / TEXTURE_REF) ** 0.25)  # flat image
    t = np.array([0.0, 3.0, 6.0, 24.0])
    np.testing.assert_allclose(texture_factor(t, -0.4), [image_scale(1.0, -0.4, float(x)) for x in t], rtol=1e-12)
    for bad in (float("nan"), 2.5, -3.0):
        with pytest.raises(OptionError):
            image_scale(1.0, bad, 6.0)
    with pytest.raises(ValueError):
        image_scale(1.0, -0.4, None)


def _texture_targets(n: int, seed: int, c_true: float):
    """Two groups of targets whose model says the same spread, but whose images have textures 3 and 12 and whose
    true spread is the model's times (T / TEXTURE_REF)^c_true."""
    from stereo_unc.mogel_maps import TEXTURE_REF

    rng = np.random.default_rng(seed)
    K = 2  # noqa: N806
    f64 = torch.float64
    groups = np.array(["smooth"] * (n // 2) + ["textured"] * (n // 2))
    tex = np.where(groups == "smooth", 3.0, 12.0)
    params = mogel.MoGParams(logits=torch.zeros(n, K, dtype=f64), p=torch.full((n, K), 0.5, dtype=f64),
                             gamma=torch.zeros(n, 1, dtype=f64), nu=torch.full((n, K), 1.0, dtype=f64),
                             alpha=torch.full((n, K), 200.0, dtype=f64), beta=torch.full((n, K), 2.0, dtype=f64))
    v = mogel.moments(params).total.numpy()
    y = torch.from_numpy(rng.standard_normal(n) * np.sqrt(v) * (tex / TEXTURE_REF) ** c_true)
    return params, y, groups, tex


def test_fit_scale_power_finds_the_texture_power() -> None:
    """Without textures no scale brings a smooth and a textured group to nominal together; with them the fit
    finds the texture power the targets were drawn with."""
    from stereo_unc.calibration import fit_scale_power

    params, y, groups, tex = _texture_targets(8000, 4, -0.5)
    plain = fit_scale_power(params, y, groups, powers=(0.0,))
    for product in (False, True):
        cal = fit_scale_power(params, y, groups, powers=(0.0,), texture=tex, texture_powers=(-0.8, -0.5, -0.2, 0.0),
                              product_solver=product)
        assert cal.texture_power == pytest.approx(-0.5)
        assert max(abs(c - q) for g in ("smooth", "textured") for q, c in cal.after[g].items()) < 0.02
        assert cal.to_dict()["worst_error_by_texture_power"]["0"] == pytest.approx(plain.search[0.0], abs=1e-4)
    assert max(abs(c - q) for g in ("smooth", "textured") for q, c in plain.after[g].items()) > 0.1
    with pytest.raises(OptionError):
        fit_scale_power(params, y, groups, powers=(0.0,), texture=tex[:10], texture_powers=(-0.5,))


def test_critical_scales_with_a_texture_factor_give_the_coverage_of_the_mixture_cdf() -> None:
    """_Critical with a per-target factor decides inside / outside as _PIT with the same factor."""
    from stereo_unc.calibration import _PIT, LEVELS, _Critical, coverage_from_pit, half_widths
    from stereo_unc.mogel_maps import texture_factor

    p = _params(3000, K=4, seed=5)
    y = _sample(p, 6) * 1.3
    groups = np.array(["a", "b", "c"] * 1000)
    masks = {g: groups == g for g in ("a", "b", "c")}
    factor = texture_factor(np.where(groups == "a", 2.0, np.where(groups == "b", 6.0, 15.0)), -0.45)
    r = (y - p.gamma[:, 0]).abs().numpy()
    v = mogel.total_variance(p).reshape(-1).numpy()
    h = half_widths(p, LEVELS, 0.8)
    crit, pit = _Critical(r, v, h, 0.2, masks, LEVELS, factor), _PIT(p, y, 0.2, 0.8, factor)
    for s in (0.5, 1.0, 2.2):
        u, fast = pit(s), crit(s)
        for g, m in masks.items():
            for q in LEVELS:
                assert abs(fast[g][q] - coverage_from_pit(u[m], q)) <= 1.0 / m.sum() + 1e-12, (g, q, s)
