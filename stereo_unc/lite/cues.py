"""The cue head's classical confidence cues, in numpy (no torch): stereo_unc.models.cues.cue_features and the
left-right difference it reads.
"""

from __future__ import annotations

import numpy as np

from stereo_unc.lite.resample import avg_pool_same
from stereo_unc.lite.rows import hole_distance

#: LR difference given to pixels whose match has no right-view value (stereo_unc.models.cues.LR_MISSING)
LR_MISSING = np.float32(64.0)


def lr_difference(d: np.ndarray, d_right: np.ndarray) -> np.ndarray:
    """``|d(x) - d_right(x - d(x))|`` per pixel of [H,W] ``d`` with linear interpolation between the two
    neighbouring right-view columns; NaN where either neighbour has no value, the match is outside the view or
    ``d`` is not finite (stereo_unc.models.cues.lr_difference_t)."""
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


def cue_features(left: np.ndarray, d0: np.ndarray, valid: np.ndarray, gamma: np.ndarray, d_right: np.ndarray,
                 at_gamma: np.ndarray, log_var: np.ndarray) -> np.ndarray:
    """The cue maps [N_BASE_CUES + C, H, W] of stereo_unc.models.cues.cue_features for one image: RGB ``left`` in
    [0, 1] [3,H,W]; SGBM's filled disparity ``d0``, its validity ``valid``, the refinement's ``gamma``, SGBM's
    right-view disparity ``d_right`` (NaN = none) and the branch's log variance ``log_var``, all [H,W];
    ``at_gamma`` [C,H,W] (census cost around gamma and tanh of the residual)."""
    grey = np.float32(0.299) * left[0] + np.float32(0.587) * left[1] + np.float32(0.114) * left[2]
    sgbm_left = np.where(valid > 0.5, d0, np.float32(np.nan))
    h, w = d0.shape
    out = np.empty((12 + at_gamma.shape[0], h, w), np.float32)
    for i, d in enumerate((sgbm_left, gamma)):
        lr = lr_difference(d, d_right)
        miss = ~np.isfinite(lr)
        out[2 * i] = np.log1p(np.minimum(np.nan_to_num(lr, nan=LR_MISSING), LR_MISSING)) / np.float32(2.0)
        out[2 * i + 1] = miss
    mean = avg_pool_same(grey, 7)
    sq = avg_pool_same(grey * grey, 7)
    std = np.sqrt(np.maximum(sq - mean * mean, np.float32(0.0)))
    gx = np.abs(grey[:, 1:] - grey[:, :-1])
    gx = avg_pool_same(np.concatenate([gx, gx[:, -1:]], 1), 3)
    x = np.arange(w, dtype=np.float32)
    quarter, one = np.float32(4.0), np.float32(1.0)
    out[4] = valid
    out[5] = np.log1p(hole_distance(valid)) / quarter
    out[6] = np.log(std + np.float32(1e-3)) / quarter + one
    out[7] = np.log(gx + np.float32(1e-3)) / quarter + one
    out[8] = mean * np.float32(2.0) - one
    out[9] = np.tanh((x - gamma) / np.float32(16.0))
    out[10] = np.log1p(np.maximum(gamma, np.float32(0.0))) / quarter
    out[11] = np.clip(log_var, np.float32(-12.0), np.float32(16.0)) / np.float32(8.0)
    out[12:] = at_gamma
    return out
