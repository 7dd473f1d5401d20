"""Regression head: optimal transport on the raw attention, low-res disparity/occlusion, upsampling and CAL.

Follows the official ``RegressionHead`` (OT variant). Every per-image statistic (the CAL's disparity
normalisation) is taken per pair, so a batch gives the same result as its pairs one at a time.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .attention import scaled_budget
from .cal import ContextAdjustmentLayer


def sinkhorn_log(attn: Tensor, phi: Tensor, iters: int) -> Tensor:
    """Log-space Sinkhorn with dustbins (official ``_optimal_transport`` before the exp).

    attn [N, H, W, W] raw logits -> log transport plan [N, H, W+1, W+1] plus ``log(2W)`` (so that ``exp``
    of it is the official ``attn_ot``).
    """
    n, h, w, _ = attn.shape
    marginal = torch.cat([torch.ones([w]), torch.tensor([w]).float()]) / (2 * w)
    log_mu = marginal.log().to(attn.device).expand(n, h, w + 1)
    sim = torch.cat([attn, phi.expand(n, h, w, 1).to(attn.dtype)], -1)
    sim = torch.cat([sim, phi.expand(n, h, 1, w + 1).to(attn.dtype)], -2)
    u = torch.zeros_like(log_mu)
    v = torch.zeros_like(log_mu)
    for _ in range(iters):
        v = log_mu - torch.logsumexp(sim + u.unsqueeze(3), dim=2)
        u = log_mu - torch.logsumexp(sim + v.unsqueeze(2), dim=3)
    out = sim + u.unsqueeze(3)
    out += v.unsqueeze(2)
    out += torch.log(torch.tensor(2.0 * w, dtype=out.dtype, device=out.device))
    return out


def _logsumexp_(x: Tensor, dim: int) -> Tensor:
    """``torch.logsumexp(x, dim)`` with the same operations (so the same values), overwriting ``x``."""
    m = x.amax(dim, keepdim=True)
    m.masked_fill_(m.abs() == float("inf"), 0)
    return x.sub_(m).exp_().sum(dim).log_().add_(m.squeeze(dim))


def sinkhorn_log_nograd(attn: Tensor, phi: Tensor, iters: int) -> Tensor:
    """:func:`sinkhorn_log` with one reused scratch map instead of two new ones per iteration (inference)."""
    n, h, w, _ = attn.shape
    marginal = torch.cat([torch.ones([w]), torch.tensor([w]).float()]) / (2 * w)
    log_mu = marginal.log().to(attn.device).expand(n, h, w + 1)
    sim = torch.empty(n, h, w + 1, w + 1, dtype=attn.dtype, device=attn.device)
    sim[..., :w, :w] = attn
    sim[..., :w, w] = phi.to(attn.dtype)
    sim[..., w, :] = phi.to(attn.dtype)
    u = torch.zeros_like(log_mu)
    v = torch.zeros_like(log_mu)
    tmp = torch.empty_like(sim)
    for _ in range(iters):
        v = log_mu - _logsumexp_(torch.add(sim, u.unsqueeze(3), out=tmp), 2)
        u = log_mu - _logsumexp_(torch.add(sim, v.unsqueeze(2), out=tmp), 3)
    out = sim.add_(u.unsqueeze(3))
    out += v.unsqueeze(2)
    out += torch.log(torch.tensor(2.0 * w, dtype=out.dtype, device=out.device))
    return out


def low_res_disparity(attn_ot: Tensor) -> tuple[Tensor, Tensor]:
    """3-px window regression around the argmax of each left pixel's matches (official, inference branch).

    attn_ot [N, H, W, W] (probabilities without dustbins) -> (disparity [N, H, W] in low-res index units,
    occlusion [N, H, W] = 1 - window mass, with mass < 0.1 set to 1 first as the official code does).
    """
    w = attn_ot.shape[-1]
    idx = torch.argmax(attn_ot, dim=-1)
    rng = torch.stack([idx - 1, idx, idx + 1], dim=-1) + 1
    pad = F.pad(attn_ot, [1, 1], value=0.0)
    wts = torch.gather(pad, -1, rng)
    norm = wts.sum(-1, keepdim=True)
    norm = torch.where(norm < 0.1, torch.ones_like(norm), norm)
    wts = wts / norm
    lin = torch.linspace(0, w - 1, w, device=attn_ot.device)
    shift = (lin[:, None] - lin[None, :]).clamp_min(0)  # [W_left, W_right]
    shift_pad = F.pad(shift, [1, 1])
    rows = torch.arange(w, device=attn_ot.device)
    pos = shift_pad[rows[:, None], rng]  # [N, H, W, 3]
    disp = (wts * pos).sum(-1)
    return disp, 1.0 - norm.squeeze(-1)


#: bytes of one row chunk of the optimal transport at inference (each image row is transported on its own).
OT_CHUNK_BYTES = 2 * 2**20


def transport_rows(raw_attn: Tensor, phi: Tensor, iters: int,
                   chunk_bytes: int = OT_CHUNK_BYTES) -> tuple[Tensor, Tensor, Tensor]:
    """Sinkhorn plan and low-res disparity/occlusion, a few image rows at a time (inference only).

    Every row's transport is independent, so each chunk runs :func:`sinkhorn_log` and :func:`low_res_disparity`
    exactly as the whole batch would (same values), while its temporaries (about ten [W'+1, W'+1] maps per row)
    stay in cache instead of streaming [N, H', W'+1, W'+1] tensors through memory some 60 times.

    Returns (attn_ot_log [N, H', W'+1, W'+1], disparity [N, H', W'], occlusion [N, H', W']).
    """
    n, h, w, _ = raw_attn.shape
    log_ot = torch.empty(n, h, w + 1, w + 1, dtype=raw_attn.dtype, device=raw_attn.device)
    disp = torch.empty(n, h, w, dtype=raw_attn.dtype, device=raw_attn.device)
    occ = torch.empty_like(disp)
    rc = max(1, scaled_budget(chunk_bytes) // max(1, (w + 1) ** 2 * raw_attn.element_size()))
    for i in range(n):
        for r0 in range(0, h, rc):
            sl = slice(r0, min(h, r0 + rc))
            lo = sinkhorn_log_nograd(raw_attn[i:i + 1, sl], phi, iters)
            log_ot[i:i + 1, sl] = lo
            d, o = low_res_disparity(lo[..., :-1, :-1].exp())
            disp[i:i + 1, sl], occ[i:i + 1, sl] = d, o
    return log_ot, disp, occ


class RegressionHead(nn.Module):
    """OT + window regression + nearest upsampling + CAL (names ``phi``, ``cal``)."""

    def __init__(self, cal: ContextAdjustmentLayer | None, sinkhorn_iters: int = 10) -> None:
        super().__init__()
        self.cal = cal
        self.phi = nn.Parameter(torch.tensor(0.0))
        self.sinkhorn_iters = sinkhorn_iters

    def forward(self, raw_attn: Tensor, left: Tensor, full_size: tuple[int, int]) -> dict[str, Tensor]:
        """raw_attn [N, H', W', W'], left (normalised image) [N, 3, H, W].

        Returns disp [N, H, W], occ [N, H, W], disp_low_res [N, H', W'] (full-resolution pixel units),
        occ_low_res [N, H', W'], attn_ot_log [N, H', W'+1, W'+1] (log of the official ``attn_ot``).
        """
        h, w = full_size
        w_low = raw_attn.shape[-1]
        scale = w / float(w_low)
        if torch.is_grad_enabled():
            log_ot = sinkhorn_log(raw_attn, self.phi, self.sinkhorn_iters)
            attn_ot = log_ot[..., :-1, :-1].exp()
            disp_low, occ_low = low_res_disparity(attn_ot)
            del attn_ot
        else:
            log_ot, disp_low, occ_low = transport_rows(raw_attn, self.phi, self.sinkhorn_iters)
        disp_low = disp_low * scale
        disp_up = F.interpolate(disp_low[:, None], size=(h, w), mode="nearest")  # [N, 1, H, W]
        occ_up = F.interpolate(occ_low[:, None], size=(h, w), mode="nearest")
        if self.cal is not None:
            n = disp_up.shape[0]
            flat = disp_up.reshape(n, -1)
            mean = flat.mean(1).view(n, 1, 1, 1)
            std = flat.std(1).view(n, 1, 1, 1) + 1e-6
            d_in, o_in = (disp_up - mean) / std, (occ_up - 0.5) / 0.5
            if not torch.is_grad_enabled():
                # the CAL's small-channel convolutions run about 2x faster on channels-last maps (oneDNN NHWC)
                cl = torch.channels_last
                d_in, o_in, left = (x.contiguous(memory_format=cl) for x in (d_in, o_in, left))
            disp_n, occ = self.cal(d_in, o_in, left)
            disp = disp_n * std + mean
        else:
            disp, occ = disp_up, occ_up
        return {"disp": disp[:, 0].contiguous(), "occ": occ[:, 0].contiguous(), "disp_low_res": disp_low,
                "occ_low_res": occ_low, "attn_ot_log": log_ot}
