"""Per-row features of the SGBM prior, in numpy (no torch): nearest valid values along the row, the hole-filling
and image-border inputs, the KITTI devkit fill of kept matches and the distance to the nearest hole.

All maps are float32 [H, W] (one image; ``valid`` as 0 / 1); rows are independent, so row bands give the same
values as the whole image.
"""

from __future__ import annotations

import numpy as np


def row_neighbours(d0: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Nearest valid prior value on the left and on the right along each row (the other side's value where one side
    has none, the pixel's own where neither has), and the distances to them (row width where none)
    (stereo_unc.models.hybrid._row_neighbours)."""
    h, w = d0.shape
    ok = valid > 0.5
    x = np.broadcast_to(np.arange(w, dtype=np.int64), (h, w))
    li = np.maximum.accumulate(np.where(ok, x, -1), axis=1)
    ri = np.minimum.accumulate(np.where(ok, x, w)[:, ::-1], axis=1)[:, ::-1]
    has_l, has_r = li >= 0, ri < w
    lv = np.take_along_axis(d0, np.clip(li, 0, w - 1), 1)
    rv = np.take_along_axis(d0, np.clip(ri, 0, w - 1), 1)
    lv, rv = np.where(has_l, lv, np.where(has_r, rv, d0)), np.where(has_r, rv, np.where(has_l, lv, d0))
    dl = np.where(has_l, x - li, w).astype(np.float32)
    dr = np.where(has_r, ri - x, w).astype(np.float32)
    return lv, rv, dl, dr


def fill_inputs(nb: tuple[np.ndarray, ...]) -> np.ndarray:
    """[4,H,W] hole-filling inputs: log1p of the nearest valid values (clamped at 0) and of the distances to them,
    divided by 4 (stereo_unc.models.hybrid._fill_inputs)."""
    lv, rv, dl, dr = nb
    out = np.stack([np.maximum(lv, np.float32(0)), np.maximum(rv, np.float32(0)), dl, dr])
    np.log1p(out, out=out)
    out /= np.float32(4.0)
    return out


def border_inputs(d0: np.ndarray, nb: tuple[np.ndarray, ...]) -> np.ndarray:
    """[3,H,W] image-border inputs ``tanh((x - d) / 16)`` for d = d0 and the nearest valid values left and right
    (stereo_unc.models.hybrid._border_inputs)."""
    x = np.arange(d0.shape[-1], dtype=np.float32)
    out = np.stack([x - d0, x - nb[0], x - nb[1]])
    out /= np.float32(16.0)
    return np.tanh(out, out=out)


def kept_prior_fill(d0: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """SGBM's kept matches with every other pixel set by the devkit's row rule (the smaller of the nearest kept values
    left and right) (stereo_unc.models.hybrid.kept_prior_fill)."""
    lv, rv, _, _ = row_neighbours(d0, valid)
    return np.where(valid > 0.5, d0, np.minimum(lv, rv))


def hole_distance(valid: np.ndarray) -> np.ndarray:
    """Distance along the row to the nearest pixel that is not valid (row width where none), float32
    (stereo_unc.models.cues._hole_distance)."""
    h, w = valid.shape
    bad = valid <= 0.5
    x = np.broadcast_to(np.arange(w, dtype=np.int64), (h, w))
    li = np.maximum.accumulate(np.where(bad, x, -(10 * w)), axis=1)
    ri = np.minimum.accumulate(np.where(bad, x, 11 * w)[:, ::-1], axis=1)[:, ::-1]
    return np.minimum(np.minimum(x - li, ri - x), w).astype(np.float32)
