"""Uncertainty metrics for one uncertainty map at a time (pure numpy + scipy).

The caller passes the per-pixel absolute error ``err = |d_hat - d_gt|`` and one uncertainty map ``unc``
(aleatoric, epistemic or total: call once per kind).  Pixels are used when ``err`` and ``unc`` are finite
(and ``gt``, when given, is finite).  Arrays may have any shape; they are flattened.

Definitions (stated once, used everywhere here):

* Sparsification (Ilg et al., ECCV 2018).  Sort pixels by decreasing uncertainty; for the removed
  fractions ``f_k = k / steps``, ``k = 0 .. steps - 1`` (the kept set is never empty), remove the
  ``floor(f_k * n)`` most uncertain pixels and evaluate the metric on the rest: ``S(f_k)``.  The oracle
  ``O(f_k)`` removes by decreasing error instead.  Metric ``"epe"`` = mean error, ``"bad3"`` = percentage of
  pixels with err > 3.  Ties in ``unc`` are broken by pixel order (stable sort).
  ``AUSE = trapezoid(S - O, f)`` and ``AURG = trapezoid(S(0) - S, f)`` over ``f`` in ``[0, 1 - 1/steps]``.
  With ``normalise=True`` both curves are divided by ``S(0)`` (curves start at 1; AUSE/AURG become
  unit-free); the default is *not normalised* (pixels / percent).
* AUC of confidence (Poggi et al., TPAMI 2021).  Sort by increasing uncertainty; for ``p = 5 %, 10 %, ...,
  100 %`` keep the ``round(p * n)`` most confident pixels and compute their bad-tau rate (fraction, not
  percent); ``AUC = np.trapezoid(rates, p)``.  Optimum ``eps + (1 - eps) ln(1 - eps)`` with ``eps`` the
  overall bad-tau rate (the area under the ideal curve on ``[0, 1]``).
* Spearman rank correlation between ``unc`` and ``err`` (average ranks for ties), on a deterministic random
  subsample of at most ``max_pixels`` pixels.
* Block-bootstrap interval of that Spearman (Kuensch 1989's moving-block idea on a fixed grid): the image
  is cut into ``block x block`` tiles, tiles holding valid pixels are drawn with replacement and the pixels of
  the drawn tiles are pooled; the interval is the percentile interval over the resamples.  Neighbouring
  pixels' errors are correlated, so a per-pixel bootstrap would be far too narrow for one image.
* Coverage of an interval ``[lo, hi]``: fraction of valid pixels with ``lo <= gt <= hi``.  AUCE = mean over
  levels of ``|coverage - nominal|``.  Sharpness = mean interval width ``hi - lo``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Literal

import numpy as np

from stereo_unc.errors import InvalidInputError, SizeMismatchError

__all__ = [
    "valid_mask",
    "sparsification",
    "ause",
    "aurg",
    "auc_confidence",
    "spearman",
    "spearman_block_ci",
    "coverage",
    "err2_over_var",
    "calibration_curve",
    "sharpness",
    "summarise_uncertainty",
]

Metric = Literal["epe", "bad3"]


def _flat(a: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64).ravel()
    if arr.size == 0:
        raise InvalidInputError(f"{name} is empty")
    return arr


def valid_mask(err: np.ndarray, unc: np.ndarray, gt: np.ndarray | None = None) -> np.ndarray:
    """Flat boolean mask of pixels usable for uncertainty metrics (finite err, unc and gt)."""
    e, u = np.asarray(err).ravel(), np.asarray(unc).ravel()
    if e.shape != u.shape:
        raise SizeMismatchError(f"error and uncertainty maps differ in size: {e.size} vs {u.size}")
    m = np.isfinite(e) & np.isfinite(u)
    if gt is not None:
        g = np.asarray(gt).ravel()
        if g.shape != e.shape:
            raise SizeMismatchError(f"error and ground-truth maps differ in size: {e.size} vs {g.size}")
        m &= np.isfinite(g)
    return m


def _pixel_metric(err: np.ndarray, metric: Metric) -> np.ndarray:
    if metric == "epe":
        return err
    if metric == "bad3":
        return (err > 3.0).astype(np.float64) * 100.0
    raise InvalidInputError(f"unknown sparsification metric {metric!r} (use 'epe' or 'bad3')")


def _kept_curve(values_sorted_keep_first: np.ndarray, n_keep: np.ndarray) -> np.ndarray:
    csum = np.cumsum(values_sorted_keep_first)
    return csum[n_keep - 1] / n_keep


def sparsification(
    err: np.ndarray, unc: np.ndarray, steps: int = 20, metric: Metric = "epe", *, normalise: bool = False
) -> dict[str, np.ndarray]:
    """Sparsification curve and its oracle (see the module docstring for the exact definition).

    Returns ``fractions`` (removed fraction, ``k / steps`` for ``k = 0..steps-1``), ``curve`` = S(f),
    ``oracle`` = O(f), and ``random`` = S(0) everywhere (the expected curve of random removal).
    """
    if steps < 2:
        raise InvalidInputError(f"sparsification needs steps >= 2, got {steps}")
    e, u = _flat(err, "error"), _flat(unc, "uncertainty")
    m = valid_mask(e, u)
    e, u = e[m], u[m]
    n = e.size
    if n == 0:
        raise InvalidInputError("no valid pixels for sparsification")
    fractions = np.arange(steps, dtype=np.float64) / steps
    n_keep = n - np.floor(fractions * n).astype(np.int64)
    n_keep = np.maximum(n_keep, 1)
    vals = _pixel_metric(e, metric)
    by_unc = vals[np.argsort(u, kind="stable")]  # most confident first: keep prefixes
    by_err = np.sort(vals, kind="stable")
    curve = _kept_curve(by_unc, n_keep)
    oracle = _kept_curve(by_err, n_keep)
    random = np.full_like(curve, curve[0])
    if normalise:
        s0 = curve[0]
        scale = s0 if s0 > 0 else 1.0
        curve, oracle, random = curve / scale, oracle / scale, random / scale
    return {"fractions": fractions, "curve": curve, "oracle": oracle, "random": random}


def _curves(
    sp_or_err: Mapping[str, np.ndarray] | np.ndarray, unc: np.ndarray | None, steps: int, metric: Metric,
    normalise: bool,
) -> Mapping[str, np.ndarray]:
    if isinstance(sp_or_err, Mapping):
        return sp_or_err
    if unc is None:
        raise InvalidInputError("give a sparsification() result, or both err and unc")
    return sparsification(sp_or_err, unc, steps, metric, normalise=normalise)


def ause(
    sp_or_err: Mapping[str, np.ndarray] | np.ndarray, unc: np.ndarray | None = None, steps: int = 20,
    metric: Metric = "epe", *, normalise: bool = False,
) -> float:
    """Area between sparsification curve and oracle: ``np.trapezoid(curve - oracle, fractions)``.

    Takes a :func:`sparsification` result, or ``err, unc`` (and ``steps``, ``metric``) to compute one.
    """
    sp = _curves(sp_or_err, unc, steps, metric, normalise)
    return float(np.trapezoid(sp["curve"] - sp["oracle"], sp["fractions"]))


def aurg(
    sp_or_err: Mapping[str, np.ndarray] | np.ndarray, unc: np.ndarray | None = None, steps: int = 20,
    metric: Metric = "epe", *, normalise: bool = False,
) -> float:
    """Area under the random-gain curve: ``np.trapezoid(curve[0] - curve, fractions)`` (> 0 is better).

    Takes a :func:`sparsification` result, or ``err, unc`` (and ``steps``, ``metric``) to compute one.
    """
    sp = _curves(sp_or_err, unc, steps, metric, normalise)
    return float(np.trapezoid(sp["curve"][0] - sp["curve"], sp["fractions"]))


def auc_confidence(
    err: np.ndarray, unc: np.ndarray, gt: np.ndarray | None = None, tau: float = 3.0, *,
    criterion: Literal["abs", "kitti"] = "abs", step: float = 0.05,
) -> dict[str, Any]:
    """AUC of the confidence curve and its optimum (Poggi et al., TPAMI 2021).

    A pixel is bad when ``err > tau`` (``criterion="abs"``) or, with ``criterion="kitti"``, when
    ``err > tau`` and ``err > 0.05 * |gt|`` (KITTI D1 rule; needs ``gt``).  Pixels with non-finite
    ``gt`` (when given), ``err`` or ``unc`` are ignored.  Returns ``fractions`` (p = step..1), ``curve``
    (bad rate of kept pixels, fraction), ``auc`` (np.trapezoid over p), ``opt`` = eps + (1 - eps) ln(1 - eps)
    with eps the overall bad rate (0 when eps == 1 is impossible: then opt = 1), and ``eps``.
    """
    e, u = _flat(err, "error"), _flat(unc, "uncertainty")
    m = valid_mask(e, u, gt)
    bad = e > tau
    if criterion == "kitti":
        if gt is None:
            raise InvalidInputError("auc_confidence(criterion='kitti') needs gt")
        g = np.asarray(gt, dtype=np.float64).ravel()
        with np.errstate(invalid="ignore"):
            bad &= e > 0.05 * np.abs(g)
    elif criterion != "abs":
        raise InvalidInputError(f"unknown criterion {criterion!r} (use 'abs' or 'kitti')")
    bad, u = bad[m].astype(np.float64), u[m]
    n = bad.size
    if n == 0:
        raise InvalidInputError("no valid pixels for the confidence AUC")
    k = int(round(1.0 / step))
    fractions = np.arange(1, k + 1, dtype=np.float64) / k
    n_keep = np.maximum(np.round(fractions * n).astype(np.int64), 1)
    curve = _kept_curve(bad[np.argsort(u, kind="stable")], n_keep)
    eps = float(bad.mean())
    opt = 1.0 if eps >= 1.0 else eps + (1.0 - eps) * np.log1p(-eps)
    return {
        "fractions": fractions,
        "curve": curve,
        "auc": float(np.trapezoid(curve, fractions)),
        "opt": float(opt),
        "eps": eps,
    }


def spearman(unc: np.ndarray, err: np.ndarray, max_pixels: int = 1_000_000, seed: int = 0) -> float:
    """Spearman's rho between uncertainty and error (ties get average ranks, scipy.stats.spearmanr).

    Non-finite pairs are dropped.  Above ``max_pixels`` pixels a fixed-seed random subsample of that size
    is used, so the result is deterministic.  NaN when fewer than 2 pixels or either input is constant.
    """
    u, e = _flat(unc, "uncertainty"), _flat(err, "error")
    m = valid_mask(e, u)
    u, e = u[m], e[m]
    if u.size > max_pixels:
        idx = np.random.default_rng(seed).choice(u.size, size=max_pixels, replace=False)
        u, e = u[idx], e[idx]
    return _rho(u, e)


def _rho(u: np.ndarray, e: np.ndarray) -> float:
    from scipy.stats import spearmanr

    if u.size < 2 or np.all(u == u[0]) or np.all(e == e[0]):
        return float("nan")
    return float(spearmanr(u, e).statistic)


def spearman_block_ci(
    unc: np.ndarray,
    err: np.ndarray,
    block: int = 32,
    n_boot: int = 500,
    level: float = 0.95,
    seed: int = 0,
    ref: tuple[np.ndarray, np.ndarray] | None = None,
) -> dict[str, float]:
    """Spearman's rho between ``unc`` and ``err`` (``[H, W]`` maps, non-finite = unused) with a spatial
    block-bootstrap percentile interval (module docstring).

    Returns ``rho`` (on all valid pixels, no subsample), ``lo`` / ``hi`` (the ``level`` interval),
    ``n_blocks`` (tiles holding valid pixels) and ``block``.  With ``ref = (unc_ref, err_ref)`` (another
    model's maps of the same pair) only pixels valid in both are used, and ``ref_rho`` and the paired
    difference ``diff = rho - ref_rho`` with its interval ``diff_lo`` / ``diff_hi`` (the same tiles drawn for
    both) are added.  NaN intervals when fewer than 2 tiles hold pixels.
    """
    u, e = np.asarray(unc, dtype=np.float64), np.asarray(err, dtype=np.float64)
    maps = [u, e] + ([np.asarray(r, dtype=np.float64) for r in ref] if ref is not None else [])
    if u.ndim != 2 or any(a.shape != u.shape for a in maps):
        raise SizeMismatchError(f"uncertainty and error maps must share one [H, W] shape, got "
                                f"{', '.join(str(a.shape) for a in maps)}")
    if block < 1 or n_boot < 1 or not 0.0 < level < 1.0:
        raise InvalidInputError(f"need block >= 1, n_boot >= 1 and 0 < level < 1 (got {block}, {n_boot}, {level})")
    m = np.logical_and.reduce([np.isfinite(a) for a in maps])
    ys, xs = np.nonzero(m)
    tiles_x = -(-u.shape[1] // block)
    ids, tile = np.unique((ys // block) * tiles_x + xs // block, return_inverse=True)
    vals = [a[ys, xs] for a in maps]
    pairs = [(vals[i], vals[i + 1]) for i in range(0, len(vals), 2)]
    full = [_rho(pu, pe) for pu, pe in pairs]
    out = {"rho": full[0], "lo": float("nan"), "hi": float("nan"), "n_blocks": float(ids.size),
           "block": float(block)}
    if ref is not None:
        out.update(ref_rho=full[1], diff=full[0] - full[1], diff_lo=float("nan"), diff_hi=float("nan"))
    if ids.size < 2:
        return out
    order = np.argsort(tile, kind="stable")
    starts = np.searchsorted(tile[order], np.arange(ids.size + 1))
    rng = np.random.default_rng(seed)
    rhos = np.empty((n_boot, len(pairs)))
    for b in range(n_boot):
        drawn = rng.integers(0, ids.size, size=ids.size)
        idx = np.concatenate([order[starts[t]:starts[t + 1]] for t in drawn])
        rhos[b] = [_rho(pu[idx], pe[idx]) for pu, pe in pairs]
    q = [(1.0 - level) / 2.0, (1.0 + level) / 2.0]
    out["lo"], out["hi"] = (float(v) for v in np.nanquantile(rhos[:, 0], q))
    if ref is not None:
        out["diff_lo"], out["diff_hi"] = (float(v) for v in np.nanquantile(rhos[:, 0] - rhos[:, 1], q))
    return out


def err2_over_var(err: np.ndarray, var: np.ndarray) -> float:
    """``mean(err^2) / mean(var)`` over all given pixels (float64): about 1 when ``var`` is a variance of the
    right size (px^2 against px^2), far below 1 when it is too large; NaN when ``mean(var) <= 0``."""
    e = np.asarray(err, dtype=np.float64).ravel()
    mv = float(np.mean(np.asarray(var, dtype=np.float64)))
    return float(np.mean(e * e) / mv) if mv > 0 else float("nan")


def coverage(lo: np.ndarray, hi: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Fraction of pixels with ``lo <= gt <= hi`` among those with finite lo, hi and gt (and ``mask``)."""
    lo_, hi_, g = (np.asarray(a, dtype=np.float64).ravel() for a in (lo, hi, gt))
    if not (lo_.shape == hi_.shape == g.shape):
        raise SizeMismatchError(f"interval and GT sizes differ: {lo_.size}, {hi_.size}, {g.size}")
    m = np.isfinite(lo_) & np.isfinite(hi_) & np.isfinite(g)
    if mask is not None:
        m &= np.asarray(mask, dtype=bool).ravel()
    if not m.any():
        return float("nan")
    return float(np.mean((g[m] >= lo_[m]) & (g[m] <= hi_[m])))


def calibration_curve(levels: Sequence[float], coverages: Sequence[float]) -> float:
    """AUCE: mean over the nominal ``levels`` of ``|coverage - level|`` (0 = perfectly calibrated)."""
    lv, cv = np.asarray(levels, dtype=np.float64), np.asarray(coverages, dtype=np.float64)
    if lv.shape != cv.shape or lv.size == 0:
        raise SizeMismatchError(f"need as many coverages as levels, got {cv.size} and {lv.size}")
    return float(np.mean(np.abs(cv - lv)))


def sharpness(lo: np.ndarray, hi: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean interval width ``hi - lo`` over pixels with finite bounds (and ``mask``)."""
    lo_, hi_ = np.asarray(lo, dtype=np.float64).ravel(), np.asarray(hi, dtype=np.float64).ravel()
    if lo_.shape != hi_.shape:
        raise SizeMismatchError(f"interval bounds differ in size: {lo_.size} vs {hi_.size}")
    m = np.isfinite(lo_) & np.isfinite(hi_)
    if mask is not None:
        m &= np.asarray(mask, dtype=bool).ravel()
    return float(np.mean(hi_[m] - lo_[m])) if m.any() else float("nan")


def summarise_uncertainty(
    err: np.ndarray, unc: np.ndarray, gt: np.ndarray | None = None, *, steps: int = 20, tau: float = 3.0,
    intervals: Mapping[float, tuple[np.ndarray, np.ndarray]] | None = None, nll: np.ndarray | None = None,
    normalise: bool = False,
) -> dict[str, float]:
    """Scalar uncertainty metrics of one uncertainty map.

    Keys: ``ause_epe``, ``aurg_epe``, ``ause_bad3``, ``aurg_bad3`` (``steps`` steps, normalised or not as
    ``normalise``), ``auc_conf`` / ``auc_opt`` / ``auc_eps`` (bad-``tau``, Poggi et al.), ``spearman``,
    ``err2_over_var`` (``mean(err^2) / mean(unc)``: about 1 when ``unc`` is a variance of the right size),
    ``nll`` (mean of the per-pixel predictive NLL map ``nll`` over valid pixels, when given),
    ``coverage@L`` and ``sharpness@L`` for each nominal level ``L`` of ``intervals`` (``{level: (lo, hi)}``,
    e.g. from ``stereo_unc.mogel.interval``; needs ``gt``), ``auce`` over those levels, ``pixels`` and
    ``steps``.
    """
    m = valid_mask(err, unc, gt)
    e = np.asarray(err, dtype=np.float64).ravel()[m]
    u = np.asarray(unc, dtype=np.float64).ravel()[m]
    out: dict[str, float] = {"pixels": float(e.size), "steps": float(steps)}
    if e.size == 0:
        return out
    for metric in ("epe", "bad3"):
        sp = sparsification(e, u, steps, metric, normalise=normalise)  # type: ignore[arg-type]
        out[f"ause_{metric}"] = ause(sp)
        out[f"aurg_{metric}"] = aurg(sp)
    ac = auc_confidence(e, u, None, tau)
    out["auc_conf"], out["auc_opt"], out["auc_eps"] = ac["auc"], ac["opt"], ac["eps"]
    out["spearman"] = spearman(u, e)
    out["err2_over_var"] = err2_over_var(e, u)
    if nll is not None:
        nv = np.asarray(nll, dtype=np.float64).ravel()
        if nv.size != m.size:
            raise SizeMismatchError(f"NLL map size {nv.size} differs from the error map size {m.size}")
        nv = nv[m]
        nv = nv[np.isfinite(nv)]
        out["nll"] = float(nv.mean()) if nv.size else float("nan")
    if intervals:
        if gt is None:
            raise InvalidInputError("interval coverage needs gt")
        g = np.asarray(gt, dtype=np.float64).ravel()
        levels, covs = [], []
        for level in sorted(intervals):
            lo, hi = intervals[level]
            lo_f, hi_f = np.asarray(lo).ravel(), np.asarray(hi).ravel()
            c = coverage(lo_f, hi_f, g, m)
            out[f"coverage@{level:g}"] = c
            out[f"sharpness@{level:g}"] = sharpness(lo_f, hi_f, m)
            levels.append(float(level))
            covs.append(c)
        out["auce"] = calibration_curve(levels, covs)
    return out
