"""The classical confidence cues that the cue head reads, in numpy (no torch): the left-right difference and the
cue maps (stereo_unc.models.cues explains each cue). The torch model and the lite runtime both call
:func:`cue_features`; the SGBM comparator's confidence reads :func:`lr_difference`.

Maps are float32 ``[..., H, W]`` (one image or a batch), channel stacks ``[..., C, H, W]``.
"""

from __future__ import annotations

import numpy as np

from stereo_unc.classical import fastmath
from stereo_unc.classical.rows import hole_distance

#: LR difference given to pixels whose match has no right-view value (SGBM hole, outside the view)
LR_MISSING = np.float32(64.0)
#: cue channels :func:`cue_features` returns before the census-cost window (whose size depends on the model)
N_BASE_CUES = 12


def lr_difference(d: np.ndarray, d_right: np.ndarray) -> np.ndarray:
    """``|d(x) - d_right(x - d(x))|`` per pixel of ``d``, ``d_right`` read by linear interpolation between the two
    neighbouring right-view columns; NaN where either neighbour has no value (NaN), the match falls outside the
    view or ``d`` is not finite. Float32, the shape of ``d``."""
    d = np.asarray(d, dtype=np.float32)
    d_right = np.asarray(d_right, dtype=np.float32)
    w = d.shape[-1]
    x = np.arange(w, dtype=np.float32)
    xs = x - np.nan_to_num(d, nan=-1e4)
    x0 = np.floor(xs)
    frac = xs - x0
    with np.errstate(invalid="ignore", over="ignore"):
        i0 = np.where(np.abs(x0) < 2.0**62, x0, -1).astype(np.int64)
    inside = (i0 >= 0) & (i0 + 1 <= w - 1) & np.isfinite(d)
    r0 = np.take_along_axis(d_right, np.clip(i0, 0, w - 1), -1)
    r1 = np.take_along_axis(d_right, np.clip(i0 + 1, 0, w - 1), -1)
    r1 = np.where(frac == 0, r0, r1)  # at an exact column only r0 matters
    with np.errstate(invalid="ignore"):
        dr = r0 * (np.float32(1.0) - frac) + r1 * frac
        diff = np.abs(d - dr)
        ok = inside & np.isfinite(dr)
    return np.where(ok, diff, np.float32(np.nan)).astype(np.float32)


def avg_pool_same(a: np.ndarray, k: int) -> np.ndarray:
    """The mean over the ``k`` x ``k`` window (odd ``k``) centred on each pixel of ``a`` [..., H, W], counting only
    the window's pixels inside the image. Summed window row by window row, left to right, in float32."""
    r = k // 2
    h, w = a.shape[-2:]
    pad = np.pad(a, [(0, 0)] * (a.ndim - 2) + [(r, r), (r, r)])
    acc = np.zeros(a.shape, np.float32)
    for dy in range(k):
        for dx in range(k):
            acc += pad[..., dy : dy + h, dx : dx + w]
    box = np.ones(k, np.float32)
    cy = np.convolve(np.pad(np.ones(h, np.float32), r), box, mode="valid")  # window rows inside the image
    cx = np.convolve(np.pad(np.ones(w, np.float32), r), box, mode="valid")
    acc /= (cy[:, None] * cx[None, :]).astype(np.float32)
    return acc


def cue_features(left: np.ndarray, d0: np.ndarray, valid: np.ndarray, gamma: np.ndarray, d_right: np.ndarray,
                 at_gamma: np.ndarray, log_var: np.ndarray) -> np.ndarray:
    """The cue maps ``[..., N_BASE_CUES + C, H, W]``, each bounded and roughly unit-scaled: the LR difference and
    its missing mask for SGBM's kept matches and for ``gamma``, SGBM validity, distance to its holes, local grey
    standard deviation, horizontal gradient, brightness, the image border, ``gamma`` itself, the branch's log
    variance, then ``at_gamma``. Inputs: RGB ``left`` in [0, 1] ``[..., 3, H, W]``; SGBM's filled disparity ``d0``,
    its validity, the final disparity ``gamma``, SGBM's right-view disparity ``d_right`` (NaN = none) and the
    uncertainty branch's log total variance ``log_var``, all ``[..., H, W]``; ``at_gamma`` ``[..., C, H, W]`` (the
    census cost around gamma and tanh of the residual)."""
    f32 = np.float32
    grey = f32(0.299) * left[..., 0, :, :] + f32(0.587) * left[..., 1, :, :] + f32(0.114) * left[..., 2, :, :]
    sgbm_left = np.where(valid > 0.5, d0, f32(np.nan))
    w = d0.shape[-1]
    out = np.empty((*d0.shape[:-2], N_BASE_CUES + at_gamma.shape[-3], *d0.shape[-2:]), np.float32)
    for i, d in enumerate((sgbm_left, gamma)):
        lr = lr_difference(d, d_right)
        out[..., 2 * i, :, :] = fastmath.log1p(np.minimum(np.nan_to_num(lr, nan=LR_MISSING), LR_MISSING)) / f32(2.0)
        out[..., 2 * i + 1, :, :] = ~np.isfinite(lr)
    mean = avg_pool_same(grey, 7)
    sq = avg_pool_same(grey * grey, 7)
    std = np.sqrt(np.maximum(sq - mean * mean, f32(0.0)))
    gx = np.abs(grey[..., 1:] - grey[..., :-1])
    gx = avg_pool_same(np.concatenate([gx, gx[..., -1:]], -1), 3)
    x = np.arange(w, dtype=np.float32)
    quarter, one = f32(4.0), f32(1.0)
    out[..., 4, :, :] = valid
    out[..., 5, :, :] = fastmath.log1p(hole_distance(valid)) / quarter
    out[..., 6, :, :] = fastmath.log(std + f32(1e-3)) / quarter + one
    out[..., 7, :, :] = fastmath.log(gx + f32(1e-3)) / quarter + one
    out[..., 8, :, :] = mean * f32(2.0) - one
    out[..., 9, :, :] = np.tanh((x - gamma) / f32(16.0))
    out[..., 10, :, :] = fastmath.log1p(np.maximum(gamma, f32(0.0))) / quarter
    out[..., 11, :, :] = np.clip(log_var, f32(-12.0), f32(16.0)) / f32(8.0)
    out[..., N_BASE_CUES:, :, :] = at_gamma
    return out
