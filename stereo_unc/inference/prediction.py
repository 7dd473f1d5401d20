"""What a prediction returns, and the torch-free steps that finish one (shared by both runtimes).

:class:`Prediction` (per-pixel maps and ``meta``), the range guard :func:`_keep_in_range` and variance bound
:func:`_bound_variance`, the image-level MoG-EL
summary :func:`_summary` and :func:`_upscale` of a reduced-scale prediction need only numpy and OpenCV, so the
torch predictor (:mod:`stereo_unc.inference.predictor`, which re-exports them) and the torch-free runtime
(:mod:`stereo_unc.lite`) share them.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from stereo_unc.classical.range import MIN_SIZE
from stereo_unc.errors import InvalidInputError, SizeMismatchError

if TYPE_CHECKING:
    from stereo_unc import mogel


@dataclass
class Prediction:
    """Per-pixel outputs at the input resolution (float32 unless noted) and metadata.

    ``aleatoric`` / ``epistemic``: the per-pixel responsibility-weighted variances of stereo_unc.mogel.moments
    (px^2), brought within the searched range's bound by :func:`_bound_variance`; ``components``: argmax_k
    p_k (int16), relabelled sharp -> broad where the weights record fixes an order (stereo_unc.inference.components;
    legend in ``meta["components"]``); ``occlusion``: probability in [0, 1]. Maps a model cannot produce are None
    (e.g. SGBM has no uncertainty; the hybrid models predict no occlusion). A model with a refinement ensemble
    splits the same total by its members' disagreement instead (stereo_unc.mogel_maps.ensemble_split); MoG-EL's
    own split is then in ``mogel_aleatoric`` / ``mogel_epistemic`` (guarded and bounded like the others; None for
    other models).
    ``params``: the MoG-EL parameters (torch, CPU) when asked for with ``keep_params=True`` (torch runtime
    only). ``intervals``: level name ("68") -> half-width ``q`` (px) of the central predictive interval
    ``disparity -+ q`` when asked for with ``intervals=`` (torch runtime only; stereo_unc.inference.intervals).
    """

    disparity: np.ndarray
    aleatoric: np.ndarray | None = None
    epistemic: np.ndarray | None = None
    components: np.ndarray | None = None
    occlusion: np.ndarray | None = None
    valid: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    params: mogel.MoGParams | None = None
    intervals: dict[str, np.ndarray] = field(default_factory=dict)
    mogel_aleatoric: np.ndarray | None = None
    mogel_epistemic: np.ndarray | None = None

    @property
    def total(self) -> np.ndarray | None:
        if self.aleatoric is None or self.epistemic is None:
            return None
        return self.aleatoric + self.epistemic


#: the per-pixel maps of a :class:`Prediction`, in the order ``meta["outputs"]`` lists them
MAPS = ("disparity", "aleatoric", "epistemic", "components", "occlusion", "mogel_aleatoric", "mogel_epistemic")


def output_names(pred: Prediction) -> list[str]:
    """The maps ``pred`` holds (``meta["outputs"]``)."""
    return [k for k in MAPS if getattr(pred, k) is not None]


def check_pair(left: np.ndarray, right: np.ndarray) -> None:
    """Both views uint8 [H,W,3], of one size, at least MIN_SIZE a side (else a one-line error)."""
    for name, a in (("left", left), ("right", right)):
        if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
            raise InvalidInputError(f"{name} image must be uint8 [H,W,3], got {a.dtype} {a.shape}")
    if left.shape != right.shape:
        raise SizeMismatchError(f"left {left.shape[1]}x{left.shape[0]} and right "
                                f"{right.shape[1]}x{right.shape[0]} differ in size")
    h, w = left.shape[:2]
    if h < MIN_SIZE or w < MIN_SIZE:
        raise InvalidInputError(f"image {w}x{h} is too small: at least {MIN_SIZE}x{MIN_SIZE} pixels needed")


def _keep_in_range(pred: Prediction, md: int, doubt: bool) -> None:
    """Outputs never leave the searched range [0, md]: larger disparities are clamped to md, and there (and, when
    the range itself is in doubt, wherever the answer lies in the top eighth of the range) the epistemic
    variance is raised to at least ``(excess + md / 8)^2``, so those pixels show as uncertain (before
    :func:`_bound_variance`, which keeps them near the top of the map). Recorded in ``meta["range_guard"]``."""
    d = pred.disparity
    over = d > md
    near = (d > 0.875 * md) if doubt else np.zeros_like(over)
    flag = over | near
    pred.meta["range_guard"] = {"clamped_pixels": int(over.sum()), "flagged_pixels": int(flag.sum()),
                                "max_disp": md}
    if not flag.any():
        return
    excess = np.maximum(d - md, 0.0)
    pred.disparity = np.minimum(d, np.float32(md)).astype(np.float32)
    floor = ((excess + md / 8.0) ** 2).astype(np.float32)
    for name in ("epistemic", "mogel_epistemic"):
        e = getattr(pred, name)
        if e is not None:
            setattr(pred, name, np.where(flag, np.maximum(e, floor), e).astype(np.float32))


def _bound_variance(pred: Prediction, md: int, doubt: bool) -> None:
    """Variance maps brought within what the searched range allows: ``V -> V c / (V + c)`` with ``c = md^2 / 4``.

    The Student-t mixture of Eq. ``uncertainty`` lives on the whole real line, and with heavy tails (alpha near
    its floor, the calibration's tail factor) its variance can exceed anything a disparity in the searched range
    [0, md] can have: by Popoviciu's inequality no distribution on an interval of length ``md`` has a variance
    above ``md^2 / 4``. The outputs never leave that range (:func:`_keep_in_range`), so a reported variance above
    it describes mass where the answer is known not to be, and a mean over pixels then follows a few such
    values. The smooth minimum ``1 / V' = 1 / V + 1 / c`` keeps ``V'`` below both ``V`` and ``c``, above
    ``min(V, c) / 2``, within 10 % of ``V`` wherever ``V <= c / 9`` (std <= md / 6), and strictly increasing in
    ``V``, so the ranking of uncertainties (Spearman, AUSE) is unchanged. Aleatoric and epistemic are scaled
    by the same factor, so their ratio is kept. When the range itself is in doubt (``meta["range"]["doubt"]``)
    the answer may lie outside it, and nothing is bounded. The predictive distribution (``params``, intervals,
    NLL) is not changed. Recorded in ``meta["variance_bound"]``."""
    if pred.aleatoric is None or pred.epistemic is None:
        return
    c = float(md) * float(md) / 4.0
    if doubt or c <= 0.0:
        pred.meta["variance_bound"] = {"max_px2": None, "why": "range in doubt" if doubt else "empty range"}
        return
    v = pred.aleatoric.astype(np.float64) + pred.epistemic
    for names in (("aleatoric", "epistemic"), ("mogel_aleatoric", "mogel_epistemic")):
        a0, e0 = getattr(pred, names[0]), getattr(pred, names[1])
        if a0 is not None and e0 is not None:
            a, e = _bounded_pair(a0, e0, c)
            setattr(pred, names[0], a)
            setattr(pred, names[1], e)
    pred.meta["variance_bound"] = {"max_px2": round(c, 3), "above_quarter_px": int((v > c / 4.0).sum())}


def _bounded_pair(ale: np.ndarray, epi: np.ndarray, c: float) -> tuple[np.ndarray, np.ndarray]:
    """Both parts of a variance times ``c / (V + c)``, V their sum (:func:`_bound_variance`), float32."""
    a, e = ale.astype(np.float64), epi.astype(np.float64)
    with np.errstate(invalid="ignore"):
        f = c / (a + e + c)
        a, e = a * f, e * f
    inf_a, inf_e = np.isposinf(ale), np.isposinf(epi)
    if inf_a.any() or inf_e.any():  # an infinite variance (alpha at 1) is the bound itself, split between the two
        both = inf_a & inf_e
        a = np.where(inf_a, np.where(both, c / 2, c), np.where(inf_e, 0.0, a))
        e = np.where(inf_e, np.where(both, c / 2, c), np.where(inf_a, 0.0, e))
    return a.astype(np.float32), e.astype(np.float32)


def guard_range(pred: Prediction, md: int | None, meta: dict[str, Any], variances: bool = True,
                steps: list[str] | None = None) -> None:
    """The searched range's guards on one prediction at its working size (every predict path, batched too), as
    far as the pipeline's ``steps`` (stereo_unc.inference.pipeline; None: both) name them: ``range_clamp``,
    :func:`_keep_in_range`, and ``variance_bound``, :func:`_bound_variance` when its maps are MoG-EL variances
    (``variances``; not SGBM's left-right ranking map), with the doubt the range pass put in ``meta["range"]``.
    Nothing runs without a range (``md`` None)."""
    if md is None:
        return
    doubt = bool((meta.get("range") or {}).get("doubt", False))
    if steps is None or "range_clamp" in steps:
        _keep_in_range(pred, md, doubt)
    if variances and (steps is None or "variance_bound" in steps):
        _bound_variance(pred, md, doubt)


def _summary(band_sums: list[dict[str, np.ndarray]]) -> dict[str, Any]:
    """The paper's image-level summary (Eqs. estimate_pik, epistemic) pooled over all pixels of all bands:
    pi_k = mean_i p_ik; epistemic_image = sum_k pi_k mean_i(beta_ik / (nu_ik (alpha_ik - 1))); likewise aleatoric."""
    tot = {k: sum(b[k] for b in band_sums) for k in band_sums[0]}
    n = float(tot["n"][0])
    pi, epi_k, ale_k = tot["p"] / n, tot["epi_k"] / n, tot["ale_k"] / n
    return {"pi": [round(float(v), 5) for v in pi], "epistemic_image": float((pi * epi_k).sum()),
            "aleatoric_image": float((pi * ale_k).sum()), "responsibility_entropy": float(tot["ent"][0] / n)}


def _upscale(pred: Prediction, W: int, H: int, sx: float) -> Prediction:
    """Bring a reduced-scale prediction back to the input size: disparities x sx, variances x sx^2."""
    def up(a: np.ndarray | None, interp: int = cv2.INTER_LINEAR) -> np.ndarray | None:
        return None if a is None else cv2.resize(a, (W, H), interpolation=interp)

    out = Prediction(disparity=up(pred.disparity) * sx, meta=pred.meta)
    out.aleatoric = None if pred.aleatoric is None else up(pred.aleatoric) * sx * sx
    out.epistemic = None if pred.epistemic is None else up(pred.epistemic) * sx * sx
    out.mogel_aleatoric = None if pred.mogel_aleatoric is None else up(pred.mogel_aleatoric) * sx * sx
    out.mogel_epistemic = None if pred.mogel_epistemic is None else up(pred.mogel_epistemic) * sx * sx
    out.components = None if pred.components is None else up(pred.components, cv2.INTER_NEAREST)
    out.occlusion = up(pred.occlusion)
    out.valid = None if pred.valid is None else up(pred.valid.astype(np.uint8), cv2.INTER_NEAREST) > 0
    out.intervals = {k: up(v) * sx for k, v in pred.intervals.items()}
    vb, rg = out.meta.get("variance_bound", {}), out.meta.get("range_guard", {})
    if vb.get("max_px2") is not None:  # the guards' figures in input px (px^2), as the maps are
        vb["max_px2"] = round(vb["max_px2"] * sx * sx, 3)
    if "max_disp" in rg:
        rg["max_disp"] = round(rg["max_disp"] * sx, 3)
    return out


def finish_prediction(pred: Prediction, md: int | None, meta: dict[str, Any], size: tuple[int, int], sx: float,
                      timings: dict[str, float], t_all: float, described: dict[str, Any],
                      pipeline: dict[str, Any]) -> Prediction:
    """The last steps of a predictor's ``predict`` (both runtimes): the range guards that the ``pipeline`` entry
    (stereo_unc.inference.pipeline.pipeline_record, kept in ``meta["pipeline"]``) lists (:func:`guard_range`,
    doubt from ``meta["range"]``; the variance bound for MoG-EL weights, ``described["K"]`` > 0), back to the input
    ``size`` (W, H) when the pair ran at a reduced scale (``sx`` != 1), the total time since ``t_all``
    (perf_counter), and ``meta``, the rounded ``timings`` and the predictor's description into ``pred.meta``; the
    component map relabelled sharp -> broad by the weights record (stereo_unc.inference.components), its legend in
    ``meta["components"]``."""
    from stereo_unc.inference.components import relabel_components

    guard_range(pred, md, meta, variances=bool(described.get("K")), steps=pipeline["steps"])
    relabel_components(pred, described)
    meta["pipeline"] = pipeline
    if sx != 1.0:
        pred = _upscale(pred, size[0], size[1], sx)
    timings["total"] = time.perf_counter() - t_all
    pred.meta.update(meta)
    pred.meta["timings_s"] = {k: round(v, 4) for k, v in timings.items()}
    pred.meta["predictor"] = described
    return pred
