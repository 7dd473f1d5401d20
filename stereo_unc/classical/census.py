"""Grey conversion, the soft census transform and the local census cost, in numpy: the one gradient-free
implementation, which the lite runtime and the torch runtime (stereo_unc.models.matching without gradients) both
call. stereo_unc.models.matching keeps a differentiable torch form of the same arithmetic for FGSM, which
differentiates the census cost with respect to both images; tests/test_census.py checks the two agree.

Channel-first float32 arrays ``[C, H, W]`` of one image.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from stereo_unc.classical.parallel import map_chunks

#: pixels per chunk of :func:`local_cost` (one [C, chunk] gather buffer stays in cache)
COST_CHUNK = 8192

_LUMA = (np.float32(0.299), np.float32(0.587), np.float32(0.114))


def to_float(img: np.ndarray) -> np.ndarray:
    """uint8 [H,W,3] -> float32 [3,H,W] in [0, 1]."""
    return np.ascontiguousarray(img.transpose(2, 0, 1)).astype(np.float32) / np.float32(255.0)


def to_grey(img: np.ndarray) -> np.ndarray:
    """[3,H,W] RGB in [0, 1] -> [H,W] luma (ITU-R BT.601 weights)."""
    r, g, b = _LUMA
    return img[0] * r + img[1] * g + img[2] * b


#: rows per work item of :func:`census_bits` (one channel's block of rows stays in cache through its five passes)
CENSUS_ROWS = 128


def census_bits(grey: np.ndarray, radius: int = 2, soft: float = 0.02) -> np.ndarray:
    """Soft census transform of [H,W] ``grey``: ``sigmoid((neighbour - centre) / soft)`` for each neighbour of the
    (2r+1)^2 window (replicate padding), row-major with the centre left out: [(2r+1)^2 - 1, H, W]. The soft
    threshold keeps it insensitive to tiny noise in flat regions and independent of gain and offset. Blocks of
    :data:`CENSUS_ROWS` rows of each channel run on stereo_unc.classical.parallel's threads (each element is
    computed alone, so neither the blocks nor the thread count change a bit)."""
    k = 2 * radius + 1
    h, w = grey.shape
    pad = np.pad(grey, radius, mode="edge")
    centre = (k * k) // 2
    out = np.empty((k * k - 1, h, w), np.float32)
    soft32 = np.float32(soft)

    def block(item: tuple[int, int]) -> None:
        j, y0 = item
        y1 = min(h, y0 + CENSUS_ROWS)
        dy, dx = divmod(j if j < centre else j + 1, k)
        o = out[j, y0:y1]
        np.subtract(pad[dy + y0 : dy + y1, dx : dx + w], grey[y0:y1], out=o)
        o /= soft32
        sigmoid(o, out=o)

    map_chunks(block, [(j, y0) for j in range(k * k - 1) for y0 in range(0, h, CENSUS_ROWS)])
    return out


def sigmoid(x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """``1 / (1 + exp(-x))`` in float32 (torch.sigmoid), in place when ``out`` is ``x``."""
    y = np.negative(x, out=out)
    with np.errstate(over="ignore"):
        np.exp(y, out=y)
    y += np.float32(1.0)
    return np.reciprocal(y, out=y)


def local_cost(left_bits: np.ndarray, right_bits: np.ndarray, disp: np.ndarray, offsets: Sequence[int]) -> np.ndarray:
    """Census cost at disparities ``disp + o`` for each integer offset ``o``: mean over the bits of
    ``|bits_l - bits_r(x - d - o)|`` with the right bits interpolated linearly along x (one floor and one weight for
    every offset), cost 1 where ``x - d - o`` falls outside ``[0, W - 1]`` (or is NaN): [len(offsets), H, W] (equal
    to a bilinear warp with border padding). Consecutive
    offsets share their gathers (the upper neighbour of ``o`` is the lower one of ``o - 1``); chunks of pixels
    run on stereo_unc.classical.parallel's threads."""
    c, h, w = right_bits.shape
    hw = h * w
    offs = list(offsets)
    lb = left_bits.reshape(c, hw)
    rb = right_bits.reshape(c, hw)
    xr = (np.arange(w, dtype=np.float32)[None, :] - disp).reshape(hw)
    x0f = np.floor(xr)
    frac = xr - x0f
    with np.errstate(invalid="ignore"):
        x0 = np.where(np.isfinite(x0f), x0f, 0).astype(np.int64)
    base = np.repeat(np.arange(h, dtype=np.int64) * w, w)
    out = np.empty((len(offs), hw), np.float32)
    n = min(COST_CHUNK, hw)
    wm1 = np.float32(w - 1)

    def chunk(s: int) -> None:
        e = min(s + n, hw)
        m = e - s
        xc, fc, bc, xrc = x0[s:e], frac[s:e], base[s:e], xr[s:e]
        lbc = lb[:, s:e]
        bufs = [np.empty((c, m), np.float32) for _ in range(3)]
        idx = np.empty(m, np.int64)
        held: tuple[int, int] | None = None  # (offset, buffer) of the last gather

        def gather(shift: int, slot: int) -> np.ndarray:
            np.subtract(xc, shift, out=idx)
            np.clip(idx, 0, w - 1, out=idx)
            np.add(idx, bc, out=idx)
            return np.take(rb, idx, axis=1, out=bufs[slot])

        for j, o in enumerate(offs):
            if held is not None and held[0] == o - 1:
                b_slot = held[1]
            else:
                b_slot = 0
                gather(o - 1, b_slot)
            a_slot = 1 - b_slot
            a = gather(o, a_slot)
            warped = np.subtract(bufs[b_slot], a, out=bufs[2])  # lerp(a, b, frac) = a + frac (b - a)
            warped *= fc
            warped += a
            np.subtract(lbc, warped, out=warped)
            np.abs(warped, out=warped)
            cst = warped.sum(0) / np.float32(c)
            shifted = xrc - np.float32(o)
            with np.errstate(invalid="ignore"):
                inside = (shifted >= 0) & (shifted <= wm1)
            out[j, s:e] = np.where(inside, cst, np.float32(1.0))
            held = (o, a_slot)

    map_chunks(chunk, range(0, hw, n))
    return out.reshape(len(offs), h, w)
