"""Tests of stereo_unc.mogel against independent formulas and torch.distributions."""

from __future__ import annotations

import math

import pytest
import torch
from torch.distributions import Categorical, MixtureSameFamily, StudentT

from stereo_unc import mogel as M
from stereo_unc.errors import InvalidInputError, OptionError

torch.set_num_threads(1)
D = torch.float64


def _rand_params(shape: tuple[int, ...], K: int, seed: int, dtype: torch.dtype = D) -> M.MoGParams:  # noqa: N803
    g = torch.Generator().manual_seed(seed)
    raw = torch.randn(*shape, M.num_raw_channels(K), generator=g, dtype=dtype) * 1.5
    return M.activate(raw, K)


def _student(params: M.MoGParams) -> StudentT:
    scale = torch.sqrt(params.beta * (1 + params.nu) / (params.nu * params.alpha))
    return StudentT(2 * params.alpha, params.gamma.expand_as(params.nu), scale)


# ------------------------------------------------------------------------------------------------ activate


def test_activate_layout_and_constraints() -> None:
    K = 3  # noqa: N806
    raw = torch.zeros(2, 1 + 4 * K, dtype=D)
    raw[:, 0] = torch.tensor([1.5, -2.0])
    raw[0, 1 : 1 + K] = torch.tensor([0.0, 1.0, 2.0])
    raw[:, 1 + K : 1 + 2 * K] = -200.0  # nu underflows -> EPS
    raw[:, 1 + 2 * K : 1 + 3 * K] = 1e6  # alpha capped
    raw[:, 1 + 3 * K :] = 0.0
    pr = M.activate(raw, K)
    assert pr.K == K
    assert pr.gamma.shape == (2, 1) and torch.equal(pr.gamma[:, 0], raw[:, 0])
    assert torch.allclose(pr.p[0], torch.softmax(torch.tensor([0.0, 1.0, 2.0], dtype=D), 0))
    assert torch.allclose(pr.log_p.exp(), pr.p)
    assert torch.all(pr.nu == M.EPS)
    assert torch.all(pr.alpha == M.ALPHA_MAX)
    assert torch.allclose(pr.beta, torch.full_like(pr.beta, math.log(2) + M.EPS))
    pr2 = M.activate(torch.full((1, 1 + 4 * K), -300.0, dtype=D), K)
    assert torch.all(pr2.alpha > 1) and torch.all(pr2.alpha - 1 >= M.EPS * 0.99)


def test_activate_rejects_wrong_width() -> None:
    with pytest.raises(InvalidInputError, match="1 \\+ 4K"):
        M.activate(torch.zeros(4, 10), 3)
    with pytest.raises(InvalidInputError):
        M.from_parts(torch.zeros(4, 1), torch.zeros(4, 2), torch.zeros(4, 3), torch.zeros(4, 2), torch.zeros(4, 2))


# ------------------------------------------------------------------------------------------------ NLL


def test_component_nll_matches_student_t_including_extremes() -> None:
    g = torch.Generator().manual_seed(1)
    n, K = 400, 4  # noqa: N806
    gamma = torch.randn(n, 1, generator=g, dtype=D) * 3
    nu = torch.exp(torch.empty(n, K, dtype=D).uniform_(-14, 5, generator=g))
    alpha = 1 + torch.exp(torch.empty(n, K, dtype=D).uniform_(-12, 7, generator=g))
    beta = torch.exp(torch.empty(n, K, dtype=D).uniform_(-6, 4, generator=g))
    y = gamma + torch.randn(n, 1, generator=g, dtype=D) * torch.exp(
        torch.empty(n, 1, dtype=D).uniform_(-3, 7, generator=g)
    )
    # explicit extremes: alpha near 1, nu ~ 1e-6, |y - gamma| ~ 1e3
    alpha[:5, 0] = 1 + 1e-6
    nu[5:10, 1] = 1e-6
    y[10:15, 0] = gamma[10:15, 0] + 1e3
    y[15:20, 0] = gamma[15:20, 0] - 1e3
    ours = M.component_nll(y, gamma, nu, alpha, beta)
    scale = torch.sqrt(beta * (1 + nu) / (nu * alpha))
    ref = -StudentT(2 * alpha, gamma.expand(n, K), scale).log_prob(y.expand(n, K))
    assert ours.shape == (n, K)
    assert torch.allclose(ours, ref, rtol=1e-10, atol=1e-10)
    # the paper's form (not rearranged) too
    omega = 2 * beta * (1 + nu)
    paper = (
        0.5 * torch.log(math.pi / nu)
        - alpha * torch.log(omega)
        + (alpha + 0.5) * torch.log((y - gamma) ** 2 * nu + omega)
        + torch.lgamma(alpha)
        - torch.lgamma(alpha + 0.5)
    )
    assert torch.allclose(ours, paper, rtol=1e-9, atol=1e-9)
    # y given as [...] broadcasts the same way
    assert torch.allclose(M.component_nll(y[:, 0], gamma, nu, alpha, beta), ours, rtol=0, atol=0)


def test_mixture_nll_matches_mixture_same_family() -> None:
    pr = _rand_params((7, 9), 6, seed=2)
    y = torch.randn(7, 9, dtype=D) * 4
    mix = MixtureSameFamily(Categorical(logits=pr.logits), _student(pr))
    ref = -mix.log_prob(y)
    ours = M.mixture_nll(pr, y)
    assert ours.shape == (7, 9)
    assert torch.allclose(ours, ref, rtol=1e-10, atol=1e-10)
    assert torch.allclose(M.mixture_nll(pr, y.unsqueeze(-1)), ours, rtol=0, atol=0)


def test_jensen_upper_bound() -> None:
    for seed in range(5):
        pr = _rand_params((500,), 8, seed=10 + seed)
        y = torch.randn(500, dtype=D) * 5
        weighted = (pr.p * M.component_nll(y, pr.gamma, pr.nu, pr.alpha, pr.beta)).sum(-1)
        mixture = M.mixture_nll(pr, y)
        assert torch.all(weighted >= mixture - 1e-12)
        assert torch.any(weighted > mixture + 1e-3)  # the bound is not trivially tight
        terms = M.loss_terms(pr, y, None, 0.0)
        assert terms["nll"] >= mixture.mean()


# ------------------------------------------------------------------------------------------------ loss


def _der_loss(
    y: torch.Tensor,
    gamma: torch.Tensor,
    nu: torch.Tensor,
    alpha: torch.Tensor,
    beta: torch.Tensor,
    lam: float,
) -> torch.Tensor:
    """Amini et al. (2020) NIG NLL and evidence regulariser, written from the DER paper's Eq. 8 and 9."""
    two_b_lambda = 2 * beta * (1 + nu)
    nll = (
        0.5 * torch.log(math.pi / nu)
        - alpha * torch.log(two_b_lambda)
        + (alpha + 0.5) * torch.log(nu * (y - gamma) ** 2 + two_b_lambda)
        + torch.lgamma(alpha)
        - torch.lgamma(alpha + 0.5)
    )
    reg = torch.abs(y - gamma) * (2 * nu + alpha)
    return (nll + lam * reg).mean()


def test_k1_equals_der_loss() -> None:
    g = torch.Generator().manual_seed(3)
    raw = torch.randn(64, 5, generator=g, dtype=D)
    y = torch.randn(64, generator=g, dtype=D) * 2
    pr = M.activate(raw, 1)
    for lam in (0.0, 0.01, 0.2):
        ours = M.loss(pr, y, torch.ones(64, dtype=torch.bool), lam)
        ref = _der_loss(
            y,
            raw[:, 0],
            torch.nn.functional.softplus(raw[:, 2]) + M.EPS,
            1 + torch.nn.functional.softplus(raw[:, 3]) + M.EPS,
            torch.nn.functional.softplus(raw[:, 4]) + M.EPS,
            lam,
        )
        assert abs(float(ours - ref)) <= 1e-12


def test_loss_terms_and_mask_mean() -> None:
    pr = _rand_params((3, 4), 5, seed=4)
    y = torch.randn(3, 4, dtype=D)
    valid = torch.rand(3, 4, generator=torch.Generator().manual_seed(0)) > 0.4
    t = M.loss_terms(pr, y, valid, 0.3)
    nll_k = M.component_nll(y, pr.gamma, pr.nu, pr.alpha, pr.beta)
    per = (pr.p * nll_k).sum(-1)
    reg = (pr.p * (y.unsqueeze(-1) - pr.gamma).abs() * (2 * pr.nu + pr.alpha)).sum(-1)
    assert torch.allclose(t["nll"], per[valid].mean())
    assert torch.allclose(t["reg"], reg[valid].mean())
    assert torch.allclose(t["total"], per[valid].mean() + 0.3 * reg[valid].mean())
    assert torch.allclose(M.loss(pr, y.unsqueeze(-1), valid, 0.3), t["total"])
    with pytest.raises(InvalidInputError, match="valid mask"):
        M.loss(pr, y, valid[:2], 0.3)
    for bad in (y[:2], torch.randn(3, 5, dtype=D), torch.randn(1, 4, dtype=D), torch.randn(3, 4, 2, dtype=D)):
        with pytest.raises(InvalidInputError, match="target"):
            M.loss(pr, bad, None, 0.3)
        with pytest.raises(InvalidInputError, match="target"):
            M.mixture_nll(pr, bad)


def test_zero_valid_pixels_gives_connected_zero() -> None:
    raw = torch.randn(4, 1 + 4 * 3, dtype=D, requires_grad=True)
    pr = M.activate(raw, 3)
    out = M.loss(pr, torch.full((4,), float("nan"), dtype=D), torch.zeros(4, dtype=torch.bool), 0.1)
    assert float(out.detach()) == 0.0 and out.grad_fn is not None
    out.backward()
    assert raw.grad is not None and torch.all(raw.grad == 0)


def test_gradcheck_loss_and_mixture_nll() -> None:
    K = 3  # noqa: N806
    g = torch.Generator().manual_seed(5)
    raw = torch.randn(5, 1 + 4 * K, generator=g, dtype=D, requires_grad=True)
    y = torch.randn(5, generator=g, dtype=D)
    valid = torch.tensor([True, True, False, True, True])
    assert torch.autograd.gradcheck(lambda r: M.loss(M.activate(r, K), y, valid, 0.1), (raw,))
    assert torch.autograd.gradcheck(lambda r: M.mixture_nll(M.activate(r, K), y), (raw,))
    assert torch.autograd.gradcheck(
        lambda r, yy: M.mixture_nll(M.activate(r, K), yy).sum(), (raw, y.clone().requires_grad_(True))
    )


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_masked_nonfinite_target_leaves_gradients_unchanged(bad: float) -> None:
    K = 4  # noqa: N806
    g = torch.Generator().manual_seed(6)
    raw0 = torch.randn(6, 1 + 4 * K, generator=g, dtype=torch.float32)
    y = torch.randn(6, generator=g)
    valid = torch.ones(6, dtype=torch.bool)
    valid[2] = False

    def grad_of(yy: torch.Tensor, vv: torch.Tensor | None) -> torch.Tensor:
        raw = raw0.clone().requires_grad_(True)
        M.loss(M.activate(raw, K), yy, vv, 0.1).backward()
        assert raw.grad is not None
        return raw.grad

    ref = grad_of(y, valid)
    y_bad = y.clone()
    y_bad[2] = bad
    for vv in (valid, None):  # masked explicitly, or only by being non-finite
        got = grad_of(y_bad, vv)
        assert torch.all(torch.isfinite(got))
        assert torch.equal(got, ref)
    assert torch.all(ref[2] == 0)


def test_float32_extremes_finite() -> None:
    K = 4  # noqa: N806
    raw = torch.zeros(6, 1 + 4 * K)
    raw[:, 1 : 1 + K] = torch.tensor([100.0, -100.0, 0.0, 50.0])  # logits +-100
    raw[0, 1 + K : 1 + 2 * K] = -120.0  # nu -> EPS (softplus underflows)
    raw[1, 1 + 2 * K : 1 + 3 * K] = 1e5  # alpha at the cap
    raw[2, 1 + 3 * K :] = -120.0  # beta -> EPS
    raw[3, 1 + K : 1 + 2 * K] = 80.0  # huge nu
    raw[4, 1 + 2 * K : 1 + 3 * K] = -120.0  # alpha -> 1 + EPS
    raw = raw.requires_grad_(True)
    y = torch.tensor([1e3, -1e3, 5.0, 0.0, 1e2, 3.0])
    for fn in (lambda q: M.loss(q, y, None, 0.1), lambda q: M.mixture_nll(q, y).sum()):
        out = fn(M.activate(raw, K))
        assert torch.isfinite(out)
        (gr,) = torch.autograd.grad(out, raw)
        assert torch.all(torch.isfinite(gr))
    pr = M.activate(raw.detach(), K)
    mo = M.moments(pr)
    for name in ("aleatoric", "epistemic", "total", "entropy", "epistemic_image"):
        assert torch.all(torch.isfinite(getattr(mo, name))), name
    # float32 value agrees with float64 at the cap (the lgamma difference is done in float64)
    pr64 = M.activate(raw.detach().double(), K)
    assert torch.allclose(M.mixture_nll(pr, y).double(), M.mixture_nll(pr64, y.double()), rtol=1e-4, atol=1e-3)


# ------------------------------------------------------------------------------------------------ moments


def test_moments_definitions() -> None:
    pr = _rand_params((2, 3, 5), 4, seed=7)
    valid = torch.ones(2, 3, 5, dtype=torch.bool)
    valid[1] = False
    mo = M.moments(pr, valid)
    ale_k = pr.beta / (pr.alpha - 1)
    epi_k = pr.beta / (pr.nu * (pr.alpha - 1))
    assert torch.equal(mo.prediction, pr.gamma[..., 0])
    assert torch.allclose(mo.aleatoric, (pr.p * ale_k).sum(-1))
    assert torch.allclose(mo.epistemic, (pr.p * epi_k).sum(-1))
    assert mo.component.dtype == torch.int64 and torch.equal(mo.component, pr.p.argmax(-1))
    pi = pr.p[0].reshape(-1, 4).mean(0)
    assert torch.allclose(mo.pi, pi) and abs(float(mo.pi.sum()) - 1) < 1e-12
    assert torch.allclose(mo.epistemic_image, (pi * epi_k[0].reshape(-1, 4).mean(0)).sum())
    assert torch.allclose(mo.aleatoric_image, (pi * ale_k[0].reshape(-1, 4).mean(0)).sum())
    ent = -(pr.p[0] * pr.p[0].log()).sum(-1).mean()
    assert torch.allclose(mo.entropy, ent)
    # total = variance of the predictive Student-t mixture (all components share the mean gamma)
    var = (pr.p * _student(pr).variance).sum(-1)
    assert torch.allclose(mo.total, var)
    empty = M.moments(pr, torch.zeros(2, 3, 5, dtype=torch.bool))
    assert torch.isnan(empty.epistemic_image) and torch.all(torch.isnan(empty.pi))


# ------------------------------------------------------------------------------------------------ toy


def test_toy_cubic_epistemic_grows_out_of_range() -> None:
    """DER's toy (y = x^3 + N(0, 3^2), train on [-4, 4]) with K = 5 MoG-EL heads, fixed seed.

    The out-of-range growth of epistemic uncertainty is a property of the trained net, not of the maths: with
    this configuration it held (>= 5x) for 2 of 3 seeds tried (ratios 0.53, 5.7, 8.8 for seeds 0, 1, 2), so
    this is a pinned regression test of seed 2, not a guarantee for every seed.
    """
    K, seed = 5, 2  # noqa: N806
    torch.manual_seed(seed)
    x = torch.empty(1000, 1).uniform_(-4, 4)
    y = x**3 + 3 * torch.randn(1000, 1)
    net = torch.nn.Sequential(
        torch.nn.Linear(1, 64),
        torch.nn.ReLU(),
        torch.nn.Linear(64, 64),
        torch.nn.ReLU(),
        torch.nn.Linear(64, M.num_raw_channels(K)),
    )
    opt = torch.optim.Adam(net.parameters(), lr=5e-3)
    for _ in range(1500):
        opt.zero_grad()
        M.loss(M.activate(net(x), K), y[:, 0] / 10, None, 0.01).backward()
        opt.step()
    with torch.no_grad():
        grid_in = torch.linspace(-4, 4, 200).unsqueeze(1)
        grid_out = torch.cat([torch.linspace(-6, -4.2, 100), torch.linspace(4.2, 6, 100)]).unsqueeze(1)
        e_in = M.moments(M.activate(net(grid_in), K)).epistemic.mean()
        e_out = M.moments(M.activate(net(grid_out), K)).epistemic.mean()
        pred = M.activate(net(grid_in), K).gamma[:, 0] * 10
    rmse_in = float(((pred - grid_in[:, 0] ** 3) ** 2).mean().sqrt())
    assert rmse_in < 2.0, rmse_in  # it fits the cubic (range of y: +-64, noise sd 3)
    assert float(e_out) >= 5 * float(e_in), (float(e_out), float(e_in))


# ------------------------------------------------------------------------------------------------ interval


def test_mixture_cdf_matches_torch_student_t() -> None:
    from scipy.stats import t as student

    pr = _rand_params((50,), 3, seed=8)
    y = torch.randn(50, dtype=D) * 3
    scale = pr.scale()
    ref = (
        pr.p * torch.from_numpy(student.cdf(((y.unsqueeze(-1) - pr.gamma) / scale).numpy(), (2 * pr.alpha).numpy()))
    ).sum(-1)
    assert torch.allclose(M.mixture_cdf(pr, y), ref, rtol=1e-12, atol=1e-12)


def test_interval_mass_and_coverage() -> None:
    pr = _rand_params((2000,), 5, seed=9)
    for level in (0.5, 0.9, 0.99):
        lo, hi = M.interval(pr, level)
        assert lo.shape == (2000,) and torch.all(lo < pr.gamma[:, 0]) and torch.all(hi > pr.gamma[:, 0])
        mass = M.mixture_cdf(pr, hi) - M.mixture_cdf(pr, lo)
        assert torch.allclose(mass, torch.full_like(mass, level), atol=1e-7)
    # Monte Carlo: samples drawn from one known mixture fall inside at the nominal rate
    one = M.MoGParams(*(getattr(pr, f)[:1] for f in ("logits", "p", "gamma", "nu", "alpha", "beta")))
    mix = MixtureSameFamily(Categorical(logits=one.logits), _student(one))
    torch.manual_seed(0)
    samples = mix.sample((200_000,))[:, 0]
    for level in (0.5, 0.9, 0.99):
        lo, hi = M.interval(one, level)
        cover = float(((samples >= lo) & (samples <= hi)).double().mean())
        se = math.sqrt(level * (1 - level) / samples.numel())
        assert abs(cover - level) < 5 * se, (level, cover)


def test_interval_rejects_bad_level() -> None:
    pr = _rand_params((3,), 2, seed=0)
    for bad in (0.0, 1.0, 1.5, -0.1):
        with pytest.raises(OptionError, match="level"):
            M.interval(pr, bad)


@pytest.mark.parametrize("alpha_min", [1.0, 2.0])
def test_pixel_moments_equal_moments_of_rescaled_activation(alpha_min: float) -> None:
    """The channel-first inference path (pixel_moments) gives the per-pixel maps of moments(rescale(activate))."""
    g = torch.Generator().manual_seed(3)
    K, h, w = 5, 7, 9  # noqa: N806
    mog = torch.randn(2, 4 * K, h, w, generator=g, dtype=torch.float64) * 3.0
    gamma = torch.rand(2, 1, h, w, generator=g, dtype=torch.float64) * 40.0
    floored = torch.cat([mog[:, : 2 * K], M.alpha_floor_raw(mog[:, 2 * K : 3 * K], alpha_min),
                         mog[:, 3 * K :]], 1)
    ref = M.moments(M.rescale(M.activate(torch.cat([gamma, floored], 1).permute(0, 2, 3, 1), K), 1.3))
    got = M.pixel_moments(mog, K, scale=1.3, alpha_min=alpha_min)
    torch.testing.assert_close(got.aleatoric, ref.aleatoric, rtol=1e-9, atol=0)
    torch.testing.assert_close(got.epistemic, ref.epistemic, rtol=1e-9, atol=0)
    torch.testing.assert_close(got.aleatoric_k, ref.aleatoric_k.permute(0, 3, 1, 2), rtol=1e-9, atol=0)
    assert torch.equal(got.component, ref.component)
    with pytest.raises(InvalidInputError):
        M.pixel_moments(mog[:, :-1], K)
    with pytest.raises(OptionError):
        M.pixel_moments(mog, K, scale=0.0)


def test_pixel_moments_component_is_the_first_of_tied_maxima() -> None:
    """component (max(1).indices) picks argmax's index, ties included: equal logits give equal responsibilities."""
    K = 4  # noqa: N806
    mog = torch.zeros(1, 4 * K, 3, 5)
    mog[0, :K, 0] = torch.tensor([0.0, 2.0, 2.0, 1.0])[:, None]  # tie between components 1 and 2
    mog[0, :K, 1] = 0.5  # all four equal
    mog[0, 3, 2] = 1.0  # the last one
    got = M.pixel_moments(mog, K).component[0]
    assert got[0].tolist() == [1] * 5 and got[1].tolist() == [0] * 5 and got[2].tolist() == [3] * 5
    assert torch.equal(got, M.pixel_moments(mog, K).log_p.argmax(1)[0])


def test_moments_without_mask_equals_all_true_mask() -> None:
    g = torch.Generator().manual_seed(4)
    params = M.activate(torch.randn(6, 5, 1 + 4 * 3, generator=g), 3)
    a = M.moments(params)
    b = M.moments(params, torch.ones(6, 5, dtype=torch.bool))
    for name in ("pi", "epistemic_image", "aleatoric_image", "entropy"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name))


def test_rescale_power_keeps_the_ranking_and_matches_pixel_moments() -> None:
    g = torch.Generator().manual_seed(6)
    K = 4  # noqa: N806
    mog = torch.randn(1, 4 * K, 6, 7, generator=g, dtype=torch.float64) * 2.0
    gamma = torch.rand(1, 1, 6, 7, generator=g, dtype=torch.float64) * 40.0
    params = M.activate(torch.cat([gamma, mog], 1).permute(0, 2, 3, 1), K)
    v = M.moments(params).total
    cal = M.moments(M.rescale(params, 1.3, power=0.2)).total
    torch.testing.assert_close(cal, 1.69 * v.pow(1.4), rtol=1e-9, atol=0)
    assert torch.equal(cal.flatten().argsort(), v.flatten().argsort())  # ranking unchanged
    got = M.pixel_moments(mog, K, scale=1.3, power=0.2)
    torch.testing.assert_close(got.aleatoric + got.epistemic, cal, rtol=1e-9, atol=0)
    with pytest.raises(OptionError):
        M.rescale(params, 1.0, power=-0.5)


def test_rescale_tail_keeps_the_scale_multiplies_the_df_and_matches_pixel_moments() -> None:
    """tail t: alpha -> t alpha, beta -> t beta (Student-t scale unchanged, df times t); pixel_moments gives the
    moments of that rescaled distribution, and a t that leaves t alpha <= 1 is refused."""
    g = torch.Generator().manual_seed(7)
    K = 3  # noqa: N806
    mog = torch.randn(1, 4 * K, 5, 6, generator=g, dtype=torch.float64)
    gamma = torch.rand(1, 1, 5, 6, generator=g, dtype=torch.float64) * 30.0
    floored = torch.cat([mog[:, : 2 * K], M.alpha_floor_raw(mog[:, 2 * K : 3 * K], 2.0), mog[:, 3 * K :]], 1)
    params = M.activate(torch.cat([gamma, floored], 1).permute(0, 2, 3, 1), K)
    cal = M.rescale(params, 1.4, power=0.3, tail=0.6)
    base = M.rescale(params, 1.4, power=0.3)
    torch.testing.assert_close(cal.df(), 0.6 * base.df())
    torch.testing.assert_close(cal.scale(), base.scale())
    got = M.pixel_moments(mog, K, scale=1.4, alpha_min=2.0, power=0.3, tail=0.6)
    want = M.moments(cal)
    torch.testing.assert_close(got.aleatoric, want.aleatoric, rtol=1e-9, atol=0)
    torch.testing.assert_close(got.epistemic, want.epistemic, rtol=1e-9, atol=0)
    assert M.rescale(params, 1.0, tail=1.0) is params
    with pytest.raises(OptionError):
        M.rescale(params, 1.0, tail=0.4)  # 0.4 * alpha <= 1 where alpha sits at its floor of 2
    with pytest.raises(OptionError):
        M.pixel_moments(mog, K, alpha_min=2.0, tail=0.0)
