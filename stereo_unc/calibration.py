"""Post-hoc calibration of the MoG-EL predictive distribution: one scale ``s`` about ``gamma`` (:func:`fit_scale`),
or a variance-dependent factor ``s * V^power`` fitted over several kinds of scene (:func:`fit_scale_power`), with
a per-image texture factor ``(T / TEXTURE_REF)^c`` (stereo_unc.mogel_maps.image_scale) when textures are given.

The predictive distribution of a pixel is the Student-t mixture of the paper's Eq. ``predictive`` (all
components centred on ``gamma``). Scaling it by ``s`` (``stereo_unc.mogel.rescale``: ``beta -> s^2 beta``) keeps
the prediction and the ranking of uncertainties and changes only how wide the intervals are. ``s`` is fitted on
held-out data (for the shipped model: the synthetic validation set, never real pairs) so that the central 68 %
and 95 % intervals cover as close to 68 % and 95 % of the targets as one scale allows.

Coverage of the central interval at level ``q`` equals the fraction of targets whose probability integral
transform ``u = F(y)`` satisfies ``|u - 1/2| <= q / 2`` (the mixture is symmetric about ``gamma``), so no
interval has to be solved for: ``F_s(y) = F(gamma + (y - gamma) / s)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from stereo_unc import mogel
from stereo_unc.errors import OptionError
from stereo_unc.mogel_maps import texture_factor

#: the levels the fit aims at (issue 6: within 5 points of nominal at 68 % and 95 %)
LEVELS: tuple[float, ...] = (0.68, 0.95)


@dataclass(frozen=True)
class Calibration:
    """``scale``: the fitted s; ``before`` / ``after``: coverage per level at s = 1 and at s; ``n``: targets."""

    scale: float
    before: dict[float, float]
    after: dict[float, float]
    n: int

    def to_dict(self) -> dict[str, object]:
        return {"scale": self.scale, "n": self.n,
                "coverage_before": {f"{k:g}": v for k, v in self.before.items()},
                "coverage_after": {f"{k:g}": v for k, v in self.after.items()}}


class _PIT:
    """F_s(y) for many s without recomputing the standardised residuals (float64 numpy). ``power``: residuals
    also divided by ``V^power`` (V the total variance, stereo_unc.mogel.rescale's per-target factor); ``tail``:
    degrees of freedom times ``tail`` (rescale's ``alpha -> t alpha, beta -> t beta`` keeps the scale);
    ``factor`` [n]: residuals also divided by this per-target factor (the texture factor of its image)."""

    def __init__(self, params: mogel.MoGParams, y: torch.Tensor, power: float = 0.0, tail: float = 1.0,
                 factor: np.ndarray | None = None) -> None:
        with torch.no_grad():
            k = params.K
            g = params.gamma.reshape(-1).double()
            scale = params.scale().reshape(-1, k).double()
            if power != 0.0:
                v = mogel.total_variance(params).reshape(-1, 1).double()
                scale = scale * v.pow(power)
            if factor is not None:
                scale = scale * torch.from_numpy(np.asarray(factor, dtype=np.float64)).reshape(-1, 1)
            self.z = ((y.reshape(-1).double() - g)[:, None] / scale).numpy()
            self.df = params.df().reshape(-1, k).double().numpy() * tail
            self.p = params.p.reshape(-1, k).double().numpy()

    def __call__(self, s: float) -> np.ndarray:
        from scipy.special import stdtr

        return (self.p * stdtr(self.df, self.z / s)).sum(-1)


def half_widths(params: mogel.MoGParams, levels: tuple[float, ...], tail: float = 1.0,
                iters: int = 32) -> np.ndarray:
    """Per target, the half-width ``H(q)`` of the central interval at each level of its mixture at unit
    calibration (``[n, len(levels)]``, float64): the root of ``sum_k p_k (2 T_{t df_k}(H / sigma_k) - 1) = q``
    (``sigma_k`` the component scales, ``t`` the tail factor), found by bisection in log space between the
    smallest and largest component half-widths (a mixture's quantile lies between its components')."""
    from scipy.special import stdtr, stdtrit

    with torch.no_grad():
        k = params.K
        sig = params.scale().reshape(-1, k).double().numpy()
        df = params.df().reshape(-1, k).double().numpy() * tail
        p = params.p.reshape(-1, k).double().numpy()
    out = np.empty((sig.shape[0], len(levels)))
    for j, q in enumerate(levels):
        comp = sig * stdtrit(df, 0.5 + q / 2.0)
        lo = np.log(comp.min(-1) * (1 - 1e-9))
        hi = np.log(comp.max(-1) * (1 + 1e-9))
        for _ in range(iters):
            mid = 0.5 * (lo + hi)
            inside = (p * (2.0 * stdtr(df, np.exp(mid)[:, None] / sig) - 1.0)).sum(-1) >= q
            hi, lo = np.where(inside, mid, hi), np.where(inside, lo, mid)
        out[:, j] = np.exp(0.5 * (lo + hi))
    return out


class _Critical:
    """Coverage of every group at every level for any scale, from each target's critical scale: with the factor
    ``s V^power`` a target lies inside the level-q interval iff ``s >= |y - gamma| / (V^power H(q))``
    (:func:`half_widths`), so coverage(s) is a sorted lookup. The same decisions as :class:`_PIT` without
    evaluating the mixture CDF per scale."""

    def __init__(self, r: np.ndarray, v: np.ndarray, h: np.ndarray, power: float,
                 masks: dict[str, np.ndarray], levels: tuple[float, ...], factor: np.ndarray | None = None) -> None:
        crit = r[:, None] / (h * (v[:, None] ** power if power != 0.0 else 1.0))
        if factor is not None:  # the per-target texture factor: inside iff s factor V^power H >= |y - gamma|
            crit = crit / factor[:, None]
        self.sorted = {g: {q: np.sort(crit[m, j]) for j, q in enumerate(levels)} for g, m in masks.items()}

    def __call__(self, s: float) -> dict[str, dict[float, float]]:
        return {g: {q: float(np.searchsorted(c, s, side="right")) / max(len(c), 1) for q, c in cq.items()}
                for g, cq in self.sorted.items()}


def coverage_from_pit(u: np.ndarray, level: float) -> float:
    """Fraction of targets inside the central interval at ``level``, from their PIT values ``u``."""
    return float(np.mean(np.abs(np.asarray(u) - 0.5) <= level / 2.0))


def fit_scale(params: mogel.MoGParams, y: torch.Tensor, levels: tuple[float, ...] = LEVELS,
              lo: float = 1e-2, hi: float = 1e2, steps: int = 161) -> Calibration:
    """Fit the scale on targets ``y`` (same leading shape as ``params``; finite values only are used).

    A log-spaced grid of ``steps`` scales in ``[lo, hi]`` is searched for the smallest worst-case coverage
    error ``max_q |cov_s(q) - q|`` (ties: the smallest summed error), then refined once on a grid 20x finer
    around the best point. Coverage is monotone in ``s``, so the grid search cannot miss a better basin.
    """
    if not levels or any(not (0.0 < q < 1.0) for q in levels):
        raise OptionError(f"calibration levels must lie strictly between 0 and 1, got {levels}")
    y = torch.as_tensor(y)
    ok = torch.isfinite(y.reshape(-1))
    if int(ok.sum()) == 0:
        raise OptionError("calibration needs at least one finite target")
    flat = mogel.MoGParams(**{f: getattr(params, f).reshape(-1, getattr(params, f).shape[-1])[ok]
                              for f in ("logits", "p", "gamma", "nu", "alpha", "beta")})
    pit = _PIT(flat, y.reshape(-1)[ok])

    def cov(s: float) -> dict[float, float]:
        u = pit(s)
        return {q: coverage_from_pit(u, q) for q in levels}

    def err(c: dict[float, float]) -> tuple[float, float]:
        d = [abs(c[q] - q) for q in levels]
        return max(d), sum(d)

    grid = np.geomspace(lo, hi, steps)
    scores = [err(cov(float(s))) for s in grid]
    best = int(min(range(len(grid)), key=lambda i: scores[i]))
    ratio = float(grid[1] / grid[0])
    fine = np.geomspace(grid[best] / ratio, grid[best] * ratio, 41)
    s_best = float(min(fine, key=lambda s: err(cov(float(s)))))
    return Calibration(scale=s_best, before=cov(1.0), after=cov(s_best), n=int(ok.sum()))


@dataclass(frozen=True)
class GroupCalibration:
    """``scale`` and ``power`` (stereo_unc.mogel.rescale) fitted over several groups of targets (kinds of
    scene); ``before`` / ``after``: coverage per group and level at (1, 0) and at the fit; ``n`` per group;
    ``search``: the best worst-case error found for each power tried."""

    scale: float
    power: float
    before: dict[str, dict[float, float]]
    after: dict[str, dict[float, float]]
    n: dict[str, int]
    search: dict[float, float]
    tail: float = 1.0
    #: the best worst-case error for each (tail, power) tried
    search_tail: dict[tuple[float, float], float] | None = None
    #: the per-image texture power (stereo_unc.mogel_maps.image_scale; 0 = none)
    texture_power: float = 0.0
    #: the best worst-case error for each texture power tried (None: no textures given)
    search_texture: dict[float, float] | None = None

    def to_dict(self) -> dict[str, object]:
        def fmt(c: dict[str, dict[float, float]]) -> dict[str, dict[str, float]]:
            return {g: {f"{q:g}": round(v, 4) for q, v in cq.items()} for g, cq in c.items()}

        out: dict[str, object] = {"scale": self.scale, "power": self.power, "tail": self.tail, "n": self.n,
                                  "coverage_before": fmt(self.before), "coverage_after": fmt(self.after),
                                  "worst_error_by_power": {f"{p:g}": round(e, 4) for p, e in self.search.items()}}
        if self.search_tail:
            out["worst_error_by_tail_power"] = {f"{t:g}/{p:g}": round(e, 4) for (t, p), e in self.search_tail.items()}
        if self.search_texture is not None:
            out["texture_power"] = self.texture_power
            out["worst_error_by_texture_power"] = {f"{c:g}": round(e, 4) for c, e in self.search_texture.items()}
        return out


def fit_scale_power(params: mogel.MoGParams, y: torch.Tensor, groups: np.ndarray,
                    powers: tuple[float, ...] = (0.0, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5),
                    levels: tuple[float, ...] = LEVELS, lo: float = 0.25, hi: float = 4.0,
                    steps: int = 57, tails: tuple[float, ...] = (1.0,), texture: np.ndarray | None = None,
                    texture_powers: tuple[float, ...] = (0.0,), product_solver: bool = False) -> GroupCalibration:
    """Fit ``(scale, power)`` so that every group's coverage at every level is as close to nominal as possible:
    the smallest worst case ``max_{group, q} |cov(q) - q|`` over a log grid of ``steps`` scales in ``[lo, hi]``
    for each power in ``powers`` (ties: the smallest summed error), the best scale refined once on a grid 8x
    finer. ``params`` and ``y`` are flat ([n, K] and [n], finite targets); ``groups`` [n] labels the targets
    (e.g. "kitti", "middlebury"), so that one kind of scene cannot buy its calibration with another's.
    ``tails``: also search the tail factor of stereo_unc.mogel.rescale over these values (each ``t`` must keep
    ``t alpha > 1`` for every target); ``search`` then holds each power's best over the tails.
    ``texture`` [n]: the texture of each target's image (stereo_unc.mogel_maps.image_texture); then also search
    the texture power over ``texture_powers`` (the per-image factor of stereo_unc.mogel_maps.image_scale).
    ``product_solver``: the half-widths by stereo_unc.mogel.half_width (what ``predict --interval`` solves, about
    6x faster on K = 20) instead of :func:`half_widths`' bisection."""
    if not levels or any(not (0.0 < q < 1.0) for q in levels):
        raise OptionError(f"calibration levels must lie strictly between 0 and 1, got {levels}")
    groups = np.asarray(groups)
    y = torch.as_tensor(y).reshape(-1)
    if y.numel() == 0 or groups.shape != (y.numel(),) or not bool(torch.isfinite(y).all()):
        raise OptionError("calibration needs finite targets, one group label each")
    names = sorted({str(g) for g in groups})
    masks = {g: groups == g for g in names}

    def cov(pit: _PIT, s: float) -> dict[str, dict[float, float]]:
        u = pit(s)
        return {g: {q: coverage_from_pit(u[m], q) for q in levels} for g, m in masks.items()}

    def err(c: dict[str, dict[float, float]]) -> tuple[float, float]:
        d = [abs(c[g][q] - q) for g in names for q in levels]
        return max(d), sum(d)

    grid = np.geomspace(lo, hi, steps)
    ratio = float(grid[1] / grid[0])
    a_min = float(params.alpha.min())
    if any(not (t > 0 and t * a_min > 1.0) for t in tails):
        raise OptionError(f"calibration tails must keep t * alpha > 1 (smallest alpha {a_min:.4g}), got {tails}")
    if texture is not None:
        texture = np.asarray(texture, dtype=np.float64).reshape(-1)
        if texture.shape != (y.numel(),):
            raise OptionError("calibration textures: one per target")
    else:
        texture_powers = (0.0,)
    factors = {float(c): (None if c == 0.0 else texture_factor(texture, c)) for c in texture_powers}
    with torch.no_grad():
        r = (y.double() - params.gamma.reshape(-1).double()).abs().numpy()
        v = mogel.total_variance(params).reshape(-1).double().numpy()
    best: tuple[tuple[float, float], float, float, float, float] | None = None
    search: dict[float, float] = {}
    search_tail: dict[tuple[float, float], float] = {}
    search_texture: dict[float, float] = {}
    for tail in tails:
        h = _product_half_widths(params, levels, tail) if product_solver else half_widths(params, levels, tail)
        for power in powers:
            for c, factor in factors.items():
                crit = _Critical(r, v, h, power, masks, levels, factor)
                s0 = float(min(grid, key=lambda s: err(crit(float(s)))))
                fine = np.geomspace(s0 / ratio, s0 * ratio, 9)
                s1 = float(min(fine, key=lambda s: err(crit(float(s)))))
                e = err(crit(s1))
                search[float(power)] = min(e[0], search.get(float(power), np.inf))
                search_tail[(float(tail), float(power))] = min(e[0], search_tail.get((float(tail), float(power)),
                                                                                     np.inf))
                search_texture[c] = min(e[0], search_texture.get(c, np.inf))
                if best is None or e < best[0]:
                    best = (e, s1, float(power), float(tail), c)
    assert best is not None
    _, s_best, p_best, t_best, c_best = best
    return GroupCalibration(scale=s_best, power=p_best, before=cov(_PIT(params, y), 1.0),
                            after=cov(_PIT(params, y, p_best, t_best, factors[c_best]), s_best),
                            n={g: int(m.sum()) for g, m in masks.items()}, search=search, tail=t_best,
                            search_tail=search_tail if len(tails) > 1 else None, texture_power=c_best,
                            search_texture=search_texture if texture is not None else None)


def _product_half_widths(params: mogel.MoGParams, levels: tuple[float, ...], tail: float = 1.0,
                         chunk: int = 50_000) -> np.ndarray:
    """:func:`half_widths` by the product's solver (stereo_unc.mogel.half_width of the tail-calibrated mixture,
    components holding at most ``mogel.PRUNE_MASS`` of a target's responsibility left out), ``chunk`` targets at
    a time: ``[n, len(levels)]`` float64."""
    n = params.gamma.reshape(-1).shape[0]
    out = np.empty((n, len(levels)))
    for i in range(0, n, chunk):
        part = mogel.MoGParams(**{f: getattr(params, f)[i : i + chunk] for f in
                                  ("logits", "p", "gamma", "nu", "alpha", "beta")})
        part = mogel.rescale(part, 1.0, 0.0, tail)
        for j, q in enumerate(levels):
            out[i : i + chunk, j] = mogel.half_width(part, q)
    return out
