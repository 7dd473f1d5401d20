"""``stereo-unc adapt`` with ground truth, first stage: fine-tune the base model's refinement U-Net on the user's
pairs.

The cue head can only choose, per pixel, between the refinement's answer gamma and SGBM's kept match; where both
are wrong it cannot help (stereo_unc.training.adapt). This stage changes gamma itself. The refinement U-Net
(stereo_unc.models.hybrid.RefineUNet, 0.57 M parameters in the default) reads maps that do not depend on its own
weights (the left image, SGBM's prior d0 and its validity, the census cost around d0, the row fill and border
inputs), so one pass of the base model per pair caches them (``refine_in`` of
stereo_unc.training.cue_fit.cache_scene, exactly as ``predict`` builds them) and the U-Net trains on crops of the
cache:

- loss: smooth-L1 of gamma (stereo_unc.models.hybrid.refined_disparity: d0 plus the bounded residual) to the GT,
  on the GT pixels of random ``crop_h x crop_w`` crops (stereo_unc.training.data.crop_origin: redrawn, up to 10
  times, until more than 5 % of it has GT); Adam at ``lr``, seeded;
- selection: every ``select_every`` steps gamma over the whole selection pairs (padded as ``predict`` pads),
  scored by the mean of its pooled EPE and bad-3 relative to the base refinement's; a step is eligible only when
  both are lower (the base refinement is step 0, so a fit that does not help keeps it).

The uncertainty U-Net stays frozen; the cue head and the calibration are refitted afterwards on the new gamma
(stereo_unc.training.adapt).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from stereo_unc.training.data import crop_origin
from stereo_unc.training.resumable import FitRun, Log, Progress, run_fit

#: the refinement input channel holding the prior's validity (stereo_unc.cue_hybrid.forward's order: the normalised
#: RGB, log1p(d0) / 4, validity, ...)
VALID = 4
#: the bad-pixel threshold of the selection score (px)
BAD_PX = 3.0


@dataclass(frozen=True)
class RefineConfig:
    """Settings of the refinement stage (defaults: ``adapt``'s)."""

    lr: float = 1e-4
    batch: int = 4
    crop_h: int = 192
    crop_w: int = 384
    select_every: int = 50
    max_steps: int = 4000
    seed: int = 0
    checkpoint_seconds: float = 60.0
    #: the weights scored and kept are an exponential moving average of the iterates (stereo_unc.training.resumable)
    ema: float = 0.995


def gamma_full(model: Any, s: Any) -> np.ndarray:
    """The refinement's answer gamma [H,W] on a whole cached scene (its ``refine_in`` padded to a multiple of
    2^levels by replication, as ``predict`` pads), without gradients."""
    from stereo_unc.models.hybrid import refined_disparity

    x = torch.from_numpy(s.refine_in.astype(np.float32))[None]
    h, w = x.shape[-2:]
    mult = 2 ** int(model.cfg.levels)
    xp = F.pad(x, (0, (-w) % mult, 0, (-h) % mult), mode="replicate")
    with torch.no_grad():
        res = model.refine(xp)[0][..., :h, :w]
        g = refined_disparity(model.cfg, torch.from_numpy(s.d0)[None, None], res, x[:, VALID : VALID + 1])
    return g[0, 0].numpy()


def pooled_errors(model: Any, scenes: Sequence[Any]) -> dict[str, float]:
    """Pooled EPE and bad-3 (%) of gamma over the GT pixels of ``scenes`` (each clamped to its cached range, as
    ``predict`` clamps)."""
    total, bad, n = 0.0, 0, 0
    for s in scenes:
        g = gamma_full(model, s)
        md = (s.meta or {}).get("max_disp")
        if md:
            g = np.minimum(g, np.float32(md))
        m = np.isfinite(s.gt) & (s.gt > 0)
        e = np.abs(g[m] - s.gt[m])
        total += float(e.sum())
        bad += int((e > BAD_PX).sum())
        n += int(m.sum())
    return {"epe": total / max(n, 1), "bad3": 100.0 * bad / max(n, 1)}


def crop_batch(scenes: Sequence[Any], rng: np.random.Generator, cfg: RefineConfig
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``cfg.batch`` random crops (input maps [B,C,h,w], d0 and GT [B,1,h,w]) of random ``scenes``; a scene
    smaller than the crop is cropped to its own size (then the batch is one crop)."""
    xs, ds, gs = [], [], []
    for _ in range(cfg.batch):
        s = scenes[int(rng.integers(len(scenes)))]
        hh, ww = s.d0.shape
        ch, cw = min(cfg.crop_h, hh), min(cfg.crop_w, ww)
        y0, x0 = crop_origin(np.isfinite(s.gt), ch, cw, rng)
        gt = s.gt[y0 : y0 + ch, x0 : x0 + cw]
        xs.append(s.refine_in[:, y0 : y0 + ch, x0 : x0 + cw].astype(np.float32))
        ds.append(s.d0[y0 : y0 + ch, x0 : x0 + cw])
        gs.append(gt)
        if (ch, cw) != (cfg.crop_h, cfg.crop_w):
            break
    return (torch.from_numpy(np.stack(xs)), torch.from_numpy(np.stack(ds))[:, None],
            torch.from_numpy(np.stack(gs))[:, None])


def crop_gamma(model: Any, x: torch.Tensor, d0: torch.Tensor) -> torch.Tensor:
    """gamma [B,1,h,w] of ``model``'s refinement on a crop batch (input maps ``x``, prior ``d0``)."""
    from stereo_unc.models.hybrid import refined_disparity

    return refined_disparity(model.cfg, d0, model.refine(x)[0], x[:, VALID : VALID + 1])


def gt_loss(g: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Smooth-L1 of ``g`` to the GT over its GT pixels (zero when it has none)."""
    known = torch.isfinite(gt) & (gt > 0)
    if not bool(known.any()):
        return (g * 0.0).sum()
    return F.smooth_l1_loss(g[known], gt[known])


def crop_loss(model: Any, x: torch.Tensor, d0: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Smooth-L1 of gamma to the GT over the GT pixels of a crop batch (zero when it has none)."""
    return gt_loss(crop_gamma(model, x, d0), gt)


def fit_refine(model: Any, fit: Sequence[Any], select: Sequence[Any], cfg: RefineConfig, ckpt: Path, plan: str,
               budget_s: float, progress: Progress | None = None, log: Log | None = None) -> FitRun:
    """Fine-tune ``model.refine`` in place (module docstring) for ``budget_s`` seconds of fitting or
    ``cfg.max_steps``, resumable from ``ckpt`` of the same ``plan``; leaves it at the chosen step (the base
    refinement when no step is eligible, or when there are no selection pairs)."""
    if any(s.refine_in is None for s in [*fit, *select]):
        raise ValueError("the cached scenes hold no refinement inputs (cache them with refine_inputs=True)")
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    net = model.refine
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)

    def loss(step: int) -> torch.Tensor:
        return crop_loss(model, *crop_batch(fit, rng, cfg))

    def evaluate(step: int, hist: list[dict[str, Any]]) -> float:
        e = pooled_errors(model, select)
        base = hist[0] if hist else e
        rel = 0.5 * (e["epe"] / max(base["epe"], 1e-9) + e["bad3"] / max(base["bad3"], 1e-9))
        hist.append({"step": step, "selection": -rel, **e})
        if step and not (e["epe"] < base["epe"] and e["bad3"] < base["bad3"]):
            return float("nan")
        return -rel

    return run_fit(net, opt, rng, loss, evaluate if select else None, max_steps=cfg.max_steps, budget_s=budget_s,
                   select_every=cfg.select_every, ckpt=ckpt, plan=plan, checkpoint_seconds=cfg.checkpoint_seconds,
                   phase="refine", progress=progress, log=log, ema=cfg.ema)
