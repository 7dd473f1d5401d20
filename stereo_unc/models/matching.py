"""Hand-crafted, domain-invariant matching costs and warping helpers shared by the cost-volume models.

Everything here is differentiable in the disparity (bilinear sampling) but has no parameters.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def to_grey(img: torch.Tensor) -> torch.Tensor:
    """[N,3,H,W] RGB in [0,1] -> [N,1,H,W] luma; without gradients on the CPU stereo_unc.classical.census.to_grey."""
    if _no_grad(img) and img.device.type == "cpu" and img.dtype == torch.float32:
        from stereo_unc.classical.census import to_grey as to_grey_np

        return torch.from_numpy(np.stack([to_grey_np(i)[None] for i in img.numpy()]))
    w = img.new_tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1)
    return (img * w).sum(1, keepdim=True)


def census_bits(grey: torch.Tensor, radius: int = 2, soft: float = 0.02) -> torch.Tensor:
    """Soft census transform: for each neighbour in a (2r+1)^2 window, sigmoid((neighbour - centre) / soft).

    Returns [N, (2r+1)^2 - 1, H, W] in [0, 1]. The soft threshold keeps it insensitive to tiny noise in
    flat regions (a hard census flips randomly there) and makes it independent of gain and offset.

    Without gradients, on the CPU, this is stereo_unc.classical.census.census_bits (the one gradient-free
    implementation, which the lite runtime runs too); the torch form below is the differentiable one (FGSM).
    """
    if _no_grad(grey) and grey.shape[1] == 1 and grey.device.type == "cpu" and grey.dtype == torch.float32:
        from stereo_unc.classical.census import census_bits as census_np

        return torch.from_numpy(np.stack([census_np(g[0], radius, soft) for g in grey.numpy()]))
    k = 2 * radius + 1
    pad = F.pad(grey, (radius, radius, radius, radius), mode="replicate")
    n, _, h, w = grey.shape
    centre = (k * k) // 2
    patches = F.unfold(pad, k).view(n, k * k, h, w)
    neigh = torch.cat([patches[:, :centre], patches[:, centre + 1 :]], 1)
    return torch.sigmoid((neigh - grey) / soft)


def _no_grad(*ts: torch.Tensor) -> bool:
    """True when no autograd graph can be recorded through ``ts`` (the in-place / ``out=`` fast paths)."""
    return not torch.is_grad_enabled() or not any(t.requires_grad for t in ts)


def warp_by_disparity(feat: torch.Tensor, disp: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample right-view features at x - disp (bilinear). feat [N,C,H,W], disp [N,1,H,W] in pixels.

    Returns (warped [N,C,H,W], inside [N,1,H,W] bool: the sample position lies in the image).
    """
    n, _, h, w = feat.shape
    xs = torch.arange(w, dtype=feat.dtype, device=feat.device).view(1, 1, w).expand(n, h, w)
    ys = torch.arange(h, dtype=feat.dtype, device=feat.device).view(1, h, 1).expand(n, h, w)
    xr = xs - disp[:, 0]
    gx = 2.0 * xr / max(w - 1, 1) - 1.0
    gy = 2.0 * ys / max(h - 1, 1) - 1.0
    grid = torch.stack([gx, gy], -1)
    warped = F.grid_sample(feat, grid, mode="bilinear", padding_mode="border", align_corners=True)
    inside = (xr >= 0) & (xr <= w - 1)
    return warped, inside.unsqueeze(1)


def local_cost(
    left_bits: torch.Tensor, right_bits: torch.Tensor, disp: torch.Tensor, offsets: torch.Tensor
) -> torch.Tensor:
    """Census cost at disparities disp + o for each integer offset o: mean |bits_l - bits_r(x - d - o)|.

    The right features are interpolated linearly along x (rows are rectified, so y is exact); the
    fractional part of x - d is the same for every integer offset, so one floor / one weight serves all
    offsets and each offset is two gathers. Returns [N, len(offsets), H, W]; positions whose match falls
    outside the right image get cost 1. Equal to bilinear ``warp_by_disparity`` with border padding.

    Without gradients, on the CPU, this is stereo_unc.classical.census.local_cost (the one gradient-free
    implementation, which the lite runtime runs too); the torch form below is the differentiable one (FGSM).
    """
    offs = offsets.round().long().tolist()
    if (_no_grad(left_bits, right_bits, disp) and left_bits.dtype == right_bits.dtype == disp.dtype == torch.float32
            and left_bits.shape == right_bits.shape and left_bits.device.type == right_bits.device.type
            == disp.device.type == "cpu" and disp.shape == (left_bits.shape[0], 1, *left_bits.shape[2:])):
        from stereo_unc.classical.census import local_cost as local_cost_np

        return torch.from_numpy(np.stack([
            local_cost_np(np.ascontiguousarray(a), np.ascontiguousarray(b), np.ascontiguousarray(d[0]), offs)
            for a, b, d in zip(left_bits.numpy(), right_bits.numpy(), disp.numpy(), strict=True)]))
    n, c, h, w = right_bits.shape
    xs = torch.arange(w, dtype=disp.dtype, device=disp.device).view(1, 1, 1, w)
    xr = xs - disp  # [N,1,H,W]
    x0 = torch.floor(xr)
    frac = xr - x0
    x0 = x0.long()
    costs = []
    for o in offs:
        i0 = x0 - o
        inside = (xr - o >= 0) & (xr - o <= w - 1)
        a = torch.gather(right_bits, 3, i0.clamp(0, w - 1).expand(n, c, h, w))
        b = torch.gather(right_bits, 3, (i0 + 1).clamp(0, w - 1).expand(n, c, h, w))
        warped = torch.lerp(a, b, frac)
        cst = (left_bits - warped).abs().mean(1, keepdim=True)
        costs.append(torch.where(inside, cst, torch.ones_like(cst)))
    return torch.cat(costs, 1)


def census_volume(left_bits: torch.Tensor, right_bits: torch.Tensor, levels: int) -> torch.Tensor:
    """Full census cost volume [N, levels, H, W] at integer disparities 0..levels-1 (cost 1 outside)."""
    n, c, h, w = left_bits.shape
    vol = left_bits.new_ones(n, levels, h, w)
    for d in range(min(levels, w)):
        vol[:, d, :, d:] = (left_bits[..., d:] - right_bits[..., : w - d]).abs().mean(1)
    return vol


def groupwise_correlation_volume(fl: torch.Tensor, fr: torch.Tensor, levels: int, groups: int) -> torch.Tensor:
    """Group-wise correlation (Guo et al., GwcNet) [N, groups, levels, H, W] of learned features."""
    n, c, h, w = fl.shape
    g = fl.view(n, groups, c // groups, h, w)
    gr = fr.view(n, groups, c // groups, h, w)
    vol = fl.new_zeros(n, groups, levels, h, w)
    for d in range(min(levels, w)):
        vol[:, :, d, :, d:] = (g[..., d:] * gr[..., : w - d]).mean(2)
    return vol


# Row chunk of cost_curve_features (bytes of one chunk's matrix product); estimate_memory counts its buffers.
CURVE_CHUNK_BYTES = 16 << 20


def cost_curve_features(left_grey: torch.Tensor, right_grey: torch.Tensor, disp: torch.Tensor, max_disp: int,
                        radius: int = 2, exclude: float = 2.0,
                        chunk_bytes: int = CURVE_CHUNK_BYTES) -> torch.Tensor:
    """Classical confidence measures of the disparity ``disp`` from the whole census cost curve, [N,3,H,W].

    The pair is averaged down to 1/2 resolution and matched there at every integer disparity 0..max_disp/2 + 1
    (one level is 2 px at the input resolution). The cost is the soft Hamming distance of the census bits of
    :func:`census_bits`, mean over bits of ``a (1 - b) + (1 - a) b`` (the census Hamming distance for hard
    bits), so a row's whole cost curve is one matrix product; rows are done in chunks of ``chunk_bytes``.
    Per pixel, with ``g`` = disp / 2 at that resolution and ``c(d)`` the cost curve:

    - ``c(g)``: the cost at the answer (linear in d between levels);
    - ``min_{|d - g| >= exclude} c(d) - c(g)``: the margin of the answer over the best competing match at
      least ``exclude`` levels away (the peak-ratio family of Hu & Mordohai's confidence measures); <= 0 where
      another disparity matches as well (repetitive texture, or the answer is wrong);
    - ``mean_d c(d) - min_d c(d)``: how distinctive the best match is at all (near 0 where the curve is flat:
      textureless regions).

    Matches left of the right view's first column are not candidates. Each half-resolution value covers a 2x2
    block of the output (odd sizes are padded by replication), so row bands that start on even rows give the
    same features as the whole image. No gradients flow (these are fixed inputs).
    """
    n, _, h, w = left_grey.shape
    with torch.no_grad():
        pad = (0, w % 2, 0, h % 2)
        grey = F.pad(torch.cat([left_grey, right_grey], 0), pad, mode="replicate")
        bl, br = census_bits(F.avg_pool2d(grey, 2), radius).chunk(2, 0)
        g = F.avg_pool2d(F.pad(disp, pad, mode="replicate"), 2) / 2.0
        c, hh, hw = bl.shape[1:]
        levels = min(int(max_disp) // 2 + 2, hw)
        a = bl.permute(0, 2, 3, 1).reshape(n * hh, hw, c)  # one row of bits per matrix
        b = br.permute(0, 2, 3, 1).reshape(n * hh, hw, c)
        g = g.reshape(n * hh, hw).clamp(0.0, levels - 1.0)
        sa, sb = a.sum(-1), b.sum(-1)
        lv = torch.arange(levels, dtype=g.dtype, device=g.device).view(1, -1, 1)
        col = torch.arange(hw, device=g.device).view(1, 1, -1)
        inside = col >= lv  # [1,L,hw]: the match x - d lies in the right view
        count = inside.sum(1).to(g.dtype)
        out = []
        step = max(1, chunk_bytes // (4 * hw * max(hw, levels)))
        for s in range(0, n * hh, step):
            e = min(s + step, n * hh)
            prod = torch.bmm(a[s:e], b[s:e].transpose(1, 2))  # [R, x, x'] = sum over bits a(x) b(x')
            vol = torch.ones((e - s, levels, hw), dtype=g.dtype, device=g.device)  # cost 1 where there is no match
            for d in range(levels):
                agree = torch.diagonal(prod, offset=-d, dim1=1, dim2=2)  # [R, hw-d]: x = i + d, x' = i
                vol[:, d, d:] = (sa[s:e, d:] + sb[s:e, : hw - d] - 2.0 * agree) / c
            gc = g[s:e].unsqueeze(1)  # [R,1,hw]
            g0 = gc.floor().clamp(max=levels - 1.0)
            frac = gc - g0
            g0 = g0.long()
            c_g = torch.lerp(vol.gather(1, g0), vol.gather(1, (g0 + 1).clamp(max=levels - 1)), frac)
            # costs lie in [0, 1] and d = 0 always has a match, so the 1s where there is none never win a minimum
            c_alt = torch.where((lv - gc).abs() >= exclude, vol, torch.ones_like(vol)).amin(1, keepdim=True)
            c_min = vol.amin(1, keepdim=True)
            mean = torch.where(inside, vol, torch.zeros_like(vol)).sum(1, keepdim=True) / count.view(1, 1, -1)
            out.append(torch.cat([c_g, c_alt - c_g, mean - c_min], 1))  # [R,3,hw]
        feats = torch.cat(out, 0).view(n, hh, 3, hw).permute(0, 2, 1, 3)
        return F.interpolate(feats, scale_factor=2.0, mode="nearest")[..., :h, :w]
