"""Resampling with PyTorch's conventions, in numpy (no torch): bilinear interpolation with ``align_corners=False``
(also row band by row band) and replicate padding. The uncertainty branch's log variance (stereo_unc.mogel_maps)
upsamples with it in both runtimes.

Channel-first float32 arrays ``[C, H, W]`` (or ``[H, W]`` where noted).
"""

from __future__ import annotations

import numpy as np


def _axis_weights(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Source indices i0, i1 and weight of i1 along one axis of ``F.interpolate(mode="bilinear",
    align_corners=False)`` (PyTorch's ``area_pixel_compute_source_index``: ``max(0, (o + 1/2) in / out - 1/2)``,
    float32)."""
    scale = np.float32(np.float32(n_in) / np.float32(n_out))
    src = (np.arange(n_out, dtype=np.float32) + np.float32(0.5)) * scale - np.float32(0.5)
    src = np.maximum(src, np.float32(0.0))
    i0 = src.astype(np.int64)
    lam = (src - i0.astype(np.float32)).astype(np.float32)
    i1 = np.minimum(i0 + 1, n_in - 1)
    return i0, i1, lam


_QUARTER, _THREE_QUARTERS = np.float32(0.25), np.float32(0.75)


def _double_width(a: np.ndarray) -> np.ndarray:
    """:func:`resize_width` to exactly twice the width, by slices: the weights there are 1 at column 0, else
    (0.25, 0.75) for even and (0.75, 0.25) for odd columns, with the last source column repeated; the same products
    and sums as the general path, so the same bits."""
    n = a.shape[-1]
    out = np.empty((*a.shape[:-1], 2 * n), np.float32)
    nxt = np.concatenate([a[..., 1:], a[..., -1:]], -1)
    even, odd = out[..., 0::2], out[..., 1::2]
    np.multiply(a, _THREE_QUARTERS, out=odd)
    odd += nxt * _QUARTER
    np.multiply(a[..., :-1], _QUARTER, out=even[..., 1:])
    even[..., 1:] += a[..., 1:] * _THREE_QUARTERS
    even[..., 0] = a[..., 0]
    return out


def resize_width(a: np.ndarray, w_out: int) -> np.ndarray:
    """Bilinear resampling of the last axis of ``a`` to ``w_out`` (the width pass of :func:`bilinear`)."""
    if w_out == 2 * a.shape[-1] and a.shape[-1] > 1:
        return _double_width(a)
    i0, i1, lam = _axis_weights(a.shape[-1], w_out)
    left, right = np.take(a, i0, axis=-1), np.take(a, i1, axis=-1)
    right *= lam
    left *= np.float32(1.0) - lam
    left += right
    return left


def bilinear_rows(a: np.ndarray, size: tuple[int, int], r0: int, r1: int) -> np.ndarray:
    """Rows ``r0:r1`` of ``F.interpolate(a[None], size, mode="bilinear", align_corners=False)[0]`` for [C,h,w] ``a``,
    from the source rows they read only: the width pass, then the
    two-row blend ``top (1 - lam) + bottom lam``."""
    h = a.shape[-2]
    i0, i1, lam = _axis_weights(h, int(size[0]))
    i0, i1, lam = i0[r0:r1], i1[r0:r1], lam[r0:r1]
    lo, hi = int(i0[0]), int(i1[-1]) + 1
    slab = resize_width(a[..., lo:hi, :], int(size[1]))
    top, bottom = slab[..., i0 - lo, :], slab[..., i1 - lo, :]
    bottom *= lam[:, None]
    top *= (np.float32(1.0) - lam)[:, None]
    top += bottom
    return top


def bilinear(a: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``F.interpolate(a[None], size, mode="bilinear", align_corners=False)[0]`` for [C,h,w] ``a``."""
    return bilinear_rows(a, size, 0, int(size[0]))


def pad_replicate(a: np.ndarray, ph: int, pw: int) -> np.ndarray:
    """``F.pad(a, (0, pw, 0, ph), mode="replicate")``: the last row / column repeated below and to the right."""
    if not ph and not pw:
        return a
    return np.pad(a, [(0, 0)] * (a.ndim - 2) + [(0, ph), (0, pw)], mode="edge")
