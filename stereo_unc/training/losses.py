"""Training losses: MoG-EL (stereo_unc.mogel.loss) plus each backbone's usual disparity terms."""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F

from stereo_unc import mogel


def _known(gt: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """GT with unknown pixels (inf / NaN) set to 0, so arithmetic on it stays finite; mask with ``valid``."""
    return torch.where(valid, gt, torch.zeros_like(gt))


def _weighted_mean(per: torch.Tensor, valid: torch.Tensor, weight: torch.Tensor | None) -> torch.Tensor:
    """Mean of per-pixel ``per`` over ``valid``, or weighted by ``weight`` (which is 0 where GT is unknown)."""
    w = valid.to(per.dtype) if weight is None else weight
    return (per * w).sum() / w.sum().clamp(min=1)


def _masked_smooth_l1(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor,
                      weight: torch.Tensor | None = None) -> torch.Tensor:
    return _weighted_mean(F.smooth_l1_loss(pred, _known(gt, valid), reduction="none"), valid, weight)


def out_of_view_weight(gt: torch.Tensor, valid: torch.Tensor, extra: float) -> torch.Tensor:
    """Per-pixel loss weights: 0 where GT is unknown, 1 + ``extra`` where the true match falls left of the right
    view (x - d < 0: nothing to match, the disparity must be extrapolated from the row), 1 elsewhere.
    ``gt`` [N,H,W] in pixels; x is the column index."""
    x = torch.arange(gt.shape[-1], device=gt.device, dtype=gt.dtype)
    oov = valid & (x - _known(gt, valid) < 0)
    return valid.to(gt.dtype) + float(extra) * oov.to(gt.dtype)


def robust_error(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor, scale: float,
                 weight: torch.Tensor | None = None) -> torch.Tensor:
    """Mean Geman-McClure penalty e^2 / (e^2 + c^2) of the disparity error e over ``valid`` (c = ``scale`` px),
    optionally weighted per pixel (``weight``, e.g. :func:`out_of_view_weight`).

    Redescending: its gradient peaks at |e| = c / sqrt(3) and vanishes for |e| >> c, so, unlike L1 (median-seeking),
    it rewards putting the estimate within a few pixels of the most likely value, which is what bad-k and KITTI's D1
    count, instead of between two competing matches. Not in the paper (an auxiliary disparity term, weight
    ``loss.w_robust``, default 0)."""
    e2 = (pred - _known(gt, valid)) ** 2
    return _weighted_mean(e2 / (e2 + float(scale) ** 2), valid, weight)


def pixel_subset(valid: torch.Tensor, fraction: float, seed: int) -> torch.Tensor:
    """A deterministic random subset (``fraction`` of pixels) of ``valid``, so the MoG-EL loss is cheaper."""
    if fraction >= 1.0:
        return valid
    g = torch.Generator().manual_seed(int(seed))
    keep = torch.rand(valid.shape, generator=g) < fraction
    return valid & keep.to(valid.device)


def relative_response(attn_log: torch.Tensor, gt_low: torch.Tensor, occ_low: torch.Tensor,
                      cols: torch.Tensor) -> torch.Tensor:
    """STTR's relative-response loss: -log of the optimal-transport mass at the true match (linearly
    interpolated between the two neighbouring right tokens) for visible pixels, and -log of the dustbin mass
    for occluded ones. ``attn_log`` [N,H',W'+1,W'+1] (log plan, dustbin last), ``gt_low`` [N,H',W'] in
    full-resolution pixels at the token positions ``cols`` (full-resolution x of each token)."""
    wl = attn_log.shape[-1] - 1
    plan = attn_log[:, :, :wl, :]  # left tokens (no dustbin row) x right tokens + dustbin
    step = float(cols[1] - cols[0]) if cols.numel() > 1 else 1.0
    x = cols.to(gt_low.dtype).view(1, 1, -1)
    pos = (x - torch.nan_to_num(gt_low, nan=0.0, posinf=0.0) - float(cols[0])) / step
    finite = torch.isfinite(gt_low)
    vis = finite & ~occ_low & (pos >= 0) & (pos <= wl - 1)
    occ = finite & (occ_low | (pos < 0))
    i0 = pos.floor().clamp(0, max(wl - 2, 0)).long()
    w1 = (pos - i0.to(pos.dtype)).clamp(0, 1)
    p0 = plan.gather(-1, i0.unsqueeze(-1)).squeeze(-1).exp()
    p1 = plan.gather(-1, (i0 + 1).clamp(max=wl - 1).unsqueeze(-1)).squeeze(-1).exp()
    match = (1 - w1) * p0 + w1 * p1
    rr_vis = -(match + 1e-6).log()
    rr_occ = -(plan[..., wl].exp() + 1e-6).log()
    n = (vis.sum() + occ.sum()).clamp(min=1)
    return (torch.where(vis, rr_vis, 0.0).sum() + torch.where(occ, rr_occ, 0.0).sum()) / n


def compute_losses(out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor], cfg: dict[str, Any],
                   K: int | None, seed: int) -> dict[str, torch.Tensor]:
    """All loss terms and their weighted ``total``.

    ``batch`` holds ``disp`` [N,H,W] (GT, +inf or NaN unknown) and ``occ`` [N,H,W] (bool). Terms:
    ``l1`` smooth-L1 of the final disparity; ``robust`` (when ``w_robust`` > 0) :func:`robust_error` of it;
    both weighted by :func:`out_of_view_weight` when ``w_out_of_view`` > 0;
    ``prior`` smooth-L1 of a learned initial disparity (cost-volume models); ``mog``: the paper's
    L_u = NLL + lam * regulariser on a random pixel subset; STTR adds ``l1_raw`` (low-resolution disparity)
    and ``occ`` (BCE of the occlusion probability).
    """
    gt = batch["disp"]
    valid = torch.isfinite(gt) & (gt >= 0)
    terms: dict[str, torch.Tensor] = {}
    weight = out_of_view_weight(gt, valid, cfg["w_out_of_view"]) if cfg.get("w_out_of_view", 0.0) else None
    terms["l1"] = _masked_smooth_l1(out["disp"], gt, valid, weight)
    total = cfg["w_l1"] * terms["l1"]
    if cfg.get("w_robust", 0.0):
        terms["robust"] = robust_error(out["disp"], gt, valid, cfg["robust_scale"], weight)
        total = total + cfg["w_robust"] * terms["robust"]
    if "prior" in out and out["prior"].requires_grad:
        terms["prior"] = _masked_smooth_l1(out["prior"], gt, valid)
        total = total + cfg["w_prior"] * terms["prior"]
    if "attn_ot_log" in out:  # STTR: low-resolution terms at the attention tokens
        rows, cols = out["sampled_rows"], out["sampled_cols"]
        g_low = gt[:, rows][:, :, cols]
        occ_low = batch["occ"][:, rows][:, :, cols] if "occ" in batch else torch.zeros_like(g_low, dtype=torch.bool)
        v_low = torch.isfinite(g_low) & (g_low >= 0)
        terms["l1_raw"] = _masked_smooth_l1(out["disp_low_res"], g_low, v_low)
        terms["rr"] = relative_response(out["attn_ot_log"], g_low, occ_low, cols)
        total = total + cfg["w_sttr_l1_raw"] * terms["l1_raw"] + cfg["w_sttr_rr"] * terms["rr"]
    if "occ" in out and "occ" in batch:
        occ_gt = batch["occ"].to(out["occ"].dtype)
        terms["occ"] = F.binary_cross_entropy(out["occ"].clamp(1e-6, 1 - 1e-6), occ_gt)
        total = total + cfg["w_sttr_occ"] * terms["occ"]
    if K and "mog_raw" in out:
        sub = pixel_subset(valid, cfg["pixel_fraction"], seed)
        params = mogel.activate(out["mog_raw"][sub], K)  # [M, 1+4K]: only the sampled pixels
        mt = mogel.loss_terms(params, gt[sub], None, cfg["lam"])
        terms["mog"] = mt["total"]
        terms["mog_nll"] = mt["nll"].detach()
        terms["mog_reg"] = mt["reg"].detach()
        with torch.no_grad():
            p = params.p
            terms["pi"] = p.mean(0) if p.shape[0] else p.new_zeros(K)
            terms["entropy"] = (-(p.clamp_min(1e-12).log() * p).sum(-1).mean() if p.shape[0]
                                else p.new_zeros(()))
        total = total + cfg["w_mog"] * terms["mog"]
    terms["total"] = total
    return terms
