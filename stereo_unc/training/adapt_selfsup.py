"""``stereo-unc adapt`` without ground truth: what the pairs alone can teach the cue head, and how to score a model
on pairs without GT.

What it learns from. The cue head blends the refinement's answer ``gamma`` with SGBM's kept matches ``a``:
``d = a + w (gamma - a)``. Its input maps already hold the soft-census matching cost of the left view against the
right view at the integer disparities ``gamma - r .. gamma + r`` (stereo_unc.classical.cues, ``at_gamma``). The
photometric loss is that cost at ``d``, read off those channels with linear interpolation between the offsets
(:func:`cost_at`): the head learns, pixel by pixel, to move towards whichever end matches the right view better,
as far as the window reaches. The census cost is a reconstruction error of the left view from the right one that
does not depend on gain or offset. A distillation term keeps the head's MoG-EL outputs at the base head's
(``w_unc``) and a weak one its blend logit (``w_logit``), so pixels whose cost has no slope stay where they were.

What it cannot know. Without GT nothing measures the size of the errors, so the uncertainty is not refitted: the
adapted model keeps the base head's MoG-EL outputs (by distillation) and the base calibration. A pair whose
matching cost is ambiguous (no texture, repetition, occlusion, reflections) gives the loss no reason to prefer the
right answer, and a wrong match with a low census cost is preferred like a right one.

Scores without GT (:func:`unsupervised_scores`): the reconstruction error of the left view from the right one
warped by the disparity (mean absolute grey difference, and the mean soft-census cost), and the left-right
consistency of the model with itself: its right-view disparity comes from the mirrored, swapped pair, and a pixel is
consistent when the two views' disparities agree within 1 px.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from stereo_unc.classical.cues import N_BASE_CUES

#: a pixel is left-right consistent when its disparity and the right view's at its match agree within this (px)
LR_TOLERANCE = 1.0
#: the loss samples pixels where gamma and SGBM's kept match differ by at least this (px): elsewhere the blend
#: weight does not move the answer
DIFFER_PX = 0.5
#: changes of the held-out census cost smaller than this (relative) count as none
NO_CHANGE = 1e-3


@dataclass(frozen=True)
class KeptCalibration:
    """The base weights' calibration, kept as it is (adapting without GT cannot refit it)."""

    scale: float
    power: float
    tail: float
    texture_power: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return {"scale": self.scale, "power": self.power, "tail": self.tail, "texture_power": self.texture_power,
                "fitted": False, "note": "kept from the base weights: without GT nothing measures the errors"}


def kept_calibration(model: Any) -> KeptCalibration:
    """The calibration in ``model``'s config (1, 0, 1 where it has none)."""
    cfg = model.cfg
    return KeptCalibration(float(getattr(cfg, "calibration_scale", 1.0)), float(getattr(cfg, "calibration_power", 0.0)),
                           float(getattr(cfg, "calibration_tail", 1.0)),
                           float(getattr(cfg, "calibration_texture_power", 0.0)))


def cost_at(costs: torch.Tensor, delta: torch.Tensor, radius: int) -> torch.Tensor:
    """The census cost at ``gamma + delta`` from the costs at ``gamma - r .. gamma + r`` (``costs`` [2r+1, ...],
    offsets in that order; ``delta`` [...]): linear between the offsets, the end offset's cost beyond the window.
    Differentiable in ``delta`` inside the window."""
    t = (delta + radius).clamp(0.0, 2.0 * radius)
    i0 = t.detach().floor().clamp(max=2 * radius - 1).long()
    frac = t - i0.to(t.dtype)
    c0 = torch.gather(costs, 0, i0[None])[0]
    c1 = torch.gather(costs, 0, (i0 + 1)[None])[0]
    return c0 + frac * (c1 - c0)


def cost_channels(cues: np.ndarray | torch.Tensor, radius: int) -> Any:
    """The ``at_gamma`` census costs of a cue stack [C,...]: channels N_BASE_CUES .. N_BASE_CUES + 2r."""
    return cues[N_BASE_CUES : N_BASE_CUES + 2 * radius + 1]


def self_loss(head: Any, teacher: Any, scene: Any, rng: np.random.Generator, crop: tuple[int, int], pixels: int,
              k: int, radius: int, w_unc: float, w_logit: float) -> torch.Tensor:
    """The self-supervised loss on ``pixels`` random pixels of a random crop of a cached scene, drawn where gamma and
    the kept match differ by :data:`DIFFER_PX` or more (all pixels when none do) (module docstring):
    mean census cost at the blended disparity + ``w_unc`` x MSE of the MoG-EL outputs to the ``teacher``'s +
    ``w_logit`` x MSE of the blend logit to the teacher's."""
    from stereo_unc.models.hybrid import blend_disparity
    from stereo_unc.training.cue_fit import alt_of

    _, h, w = scene.cues.shape
    ch, cw = min(crop[0], h), min(crop[1], w)
    y0, x0 = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
    sl = (slice(y0, y0 + ch), slice(x0, x0 + cw))
    c = torch.from_numpy(scene.cues[(slice(None), *sl)].astype(np.float32))[None]
    g_all, a_all = np.ascontiguousarray(scene.gamma[sl]).ravel(), np.ascontiguousarray(alt_of(scene)[sl]).ravel()
    apart = np.flatnonzero(np.abs(g_all - a_all) >= DIFFER_PX)  # where the blend weight moves the answer
    pool = apart if apart.size else np.arange(ch * cw)
    idx = rng.choice(pool, min(pixels, pool.size), replace=False)
    ys, xs = (torch.from_numpy(v) for v in np.divmod(idx, cw))
    out = head.at_points(c, ys, xs)
    with torch.no_grad():
        ref = teacher.at_points(c, ys, xs)
    gamma, alt = torch.from_numpy(g_all[idx]), torch.from_numpy(a_all[idx])
    d = blend_disparity(alt, gamma, out[4 * k])
    costs = cost_channels(c[0], radius)[:, ys, xs]
    photo = cost_at(costs, d - gamma, radius).mean()
    unc = ((out[: 4 * k] - ref[: 4 * k]) ** 2).mean()
    return photo + w_unc * unc + w_logit * ((out[4 * k] - ref[4 * k]) ** 2).mean()


def selection_score(head: Any, scenes: Sequence[Any], k: int, alpha_min: float, radius: int) -> dict[str, Any]:
    """The step choice without GT: minus the mean census cost at the head's disparity over every pixel of the
    ``scenes`` (higher is better), with the per-scene costs."""
    from stereo_unc.training.cue_fit import predict_head

    per = []
    for s in scenes:
        _, disp = predict_head(head, s, k, alpha_min)
        costs = torch.from_numpy(cost_channels(s.cues, radius).astype(np.float32))
        c = cost_at(costs, torch.from_numpy(disp) - torch.from_numpy(s.gamma), radius)
        per.append({"name": s.name, "census_cost": float(c.mean())})
    cost = float(np.mean([p["census_cost"] for p in per])) if per else float("nan")
    return {"selection": -cost, "census_cost": cost, "per_scene": per}


def _right_view(predictor: Any, left: np.ndarray, right: np.ndarray, max_disp: int | None) -> np.ndarray:
    """The model's disparity of the right view: the mirrored, swapped pair through the same predictor."""
    pred = predictor.predict(np.ascontiguousarray(right[:, ::-1]), np.ascontiguousarray(left[:, ::-1]),
                             max_disp=max_disp)
    return np.ascontiguousarray(pred.disparity[:, ::-1])


def pair_scores(left: np.ndarray, right: np.ndarray, disp: np.ndarray, disp_right: np.ndarray) -> dict[str, float]:
    """Scores of a disparity without GT (module docstring): ``recon_l1`` (mean |grey left - grey right at x - d|,
    grey levels 0-255, over pixels whose match is inside the right view), ``census`` (mean soft-census cost at d,
    stereo_unc.classical.census), ``lr_consistent`` (% of those pixels whose right-view disparity at the match is
    within LR_TOLERANCE) and ``inside`` (% of pixels whose match is inside the right view)."""
    import cv2

    from stereo_unc.classical.census import census_bits, local_cost, to_float, to_grey

    h, w = disp.shape
    gl, gr = to_grey(to_float(left)), to_grey(to_float(right))
    xs = np.arange(w, dtype=np.float32)[None, :] - disp.astype(np.float32)
    inside = np.isfinite(xs) & (xs >= 0) & (xs <= w - 1)
    ys = np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], (h, w))
    warped = cv2.remap(gr, np.where(inside, xs, 0).astype(np.float32), np.ascontiguousarray(ys), cv2.INTER_LINEAR)
    l1 = float(np.abs(gl - warped)[inside].mean() * 255.0) if inside.any() else float("nan")
    cost = local_cost(census_bits(gl), census_bits(gr), disp.astype(np.float32), [0])[0]
    xr = np.clip(np.rint(np.where(inside, xs, 0)), 0, w - 1).astype(np.int64)
    back = np.take_along_axis(disp_right, xr, 1)
    lr = np.abs(disp - back) <= LR_TOLERANCE
    return {"recon_l1": l1, "census": float(cost[inside].mean()) if inside.any() else float("nan"),
            "lr_consistent": float(100.0 * lr[inside].mean()) if inside.any() else float("nan"),
            "inside": float(100.0 * inside.mean())}


#: the summary keys of an unsupervised report row, in table order
SELF_KEYS = ("recon_l1", "census", "lr_consistent", "inside")


def unsupervised_scores(predictor: Any, samples: Sequence[Any], max_disp_of: Any, progress: Any = None,
                        label: str = "") -> dict[str, Any]:
    """:func:`pair_scores` of ``predictor`` on each pair (its right-view disparity from the mirrored pair) and
    their means: ``{"summary": {SELF_KEYS}, "per_pair": [...]}``. ``max_disp_of(sample)``: the pair's range."""
    per = []
    for n, s in enumerate(samples):
        md = max_disp_of(s)
        d = predictor.predict(s.left, s.right, max_disp=md).disparity
        per.append({"name": s.name, **pair_scores(s.left, s.right, d, _right_view(predictor, s.left, s.right, md))})
        if progress:
            progress("report " + label, n + 1, len(samples))
    summary = {k: float(np.mean([p[k] for p in per])) for k in SELF_KEYS}
    return {"summary": summary, "per_pair": per}


def self_verdict(base: dict[str, Any], adapted: dict[str, Any]) -> tuple[bool, str]:
    """Whether the adapted weights are better than the base on the held-out pairs without GT: the census cost (the
    loss the fit lowers) lower by at least :data:`NO_CHANGE` (relative) and the grey reconstruction error not
    higher, and a sentence saying so (better, no measurable change, or worse)."""
    b, a = base["summary"], adapted["summary"]
    rel = (a["census"] - b["census"]) / b["census"] if b["census"] else 0.0
    ok = rel <= -NO_CHANGE and a["recon_l1"] <= b["recon_l1"]
    txt = (f"held-out (no GT) census cost {b['census']:.4f} -> {a['census']:.4f}, reconstruction error "
           f"{b['recon_l1']:.2f} -> {a['recon_l1']:.2f} grey levels, left-right consistent {b['lr_consistent']:.1f} "
           f"-> {a['lr_consistent']:.1f} %")
    lead = ("the adapted model reconstructs the held-out pairs better than the base: " if ok else
            "no measurable change on the held-out pairs (census cost within 0.1 %): " if abs(rel) < NO_CHANGE else
            "the adapted model is WORSE than the base on the held-out pairs: ")
    return ok, lead + txt
