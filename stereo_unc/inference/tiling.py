"""Run a model on horizontal bands of an image and blend the bands without seams.

STTR attends along whole rows and the cost-volume models search along rows, so bands of full rows keep
every match inside one band: only the vertical context of the convolutions is cut, and ``overlap`` rows on
each side give it back. Bands are blended with linear weights over the overlap (1 in a band's core,
falling to ~0 at its cut edges, 1 at the image's own top and bottom); discrete maps (the component index)
take the value of the band with the larger weight. Measured: see tests/test_tiling.py (tiled vs untiled).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

DEFAULT_OVERLAP = 48


@dataclass(frozen=True)
class TilePlan:
    """How to tile one image: bands of ``rows`` core rows with ``overlap`` rows of context on each side."""

    rows: int
    overlap: int


@dataclass(frozen=True)
class Band:
    y0: int  # first row computed
    y1: int  # one past the last row computed
    c0: int  # first row of the core (rows this band owns)
    c1: int


def plan_bands(height: int, rows: int, overlap: int = DEFAULT_OVERLAP, multiple: int = 16) -> list[Band]:
    """Cores of ``rows`` rows (a multiple of ``multiple``) covering the image, each computed with up to
    ``overlap`` extra rows above and below."""
    rows = max(multiple, (rows // multiple) * multiple)
    if rows >= height:
        return [Band(0, height, 0, height)]
    bands = []
    for c0 in range(0, height, rows):
        c1 = min(height, c0 + rows)
        bands.append(Band(max(0, c0 - overlap), min(height, c1 + overlap), c0, c1))
    return bands


def balanced_rows(height: int, rows: int, multiple: int = 16) -> int:
    """The core height, at most ``rows`` (rounded down to a ``multiple``), that covers ``height`` in as few bands
    as ``rows`` does, with the bands as equal as the ``multiple`` allows (no thin last band that costs its full
    overlap for a few rows)."""
    rows = max(multiple, (rows // multiple) * multiple)
    n = -(-height // rows)  # ceil
    core = -(-height // n)
    return min(rows, -(-core // multiple) * multiple)


def _weights(b: Band, height: int, overlap: int) -> np.ndarray:
    y = np.arange(b.y0, b.y1, dtype=np.float64)
    w = np.ones_like(y)
    if overlap > 0:
        if b.y0 > 0:  # cut edge above: ramp from the computed edge up to the core + overlap/2 beyond it
            w = np.minimum(w, np.clip((y - b.y0 + 0.5) / (2 * (b.c0 - b.y0) + 1e-9), 1e-6, 1.0))
        if b.y1 < height:
            w = np.minimum(w, np.clip((b.y1 - 0.5 - y) / (2 * (b.y1 - b.c1) + 1e-9), 1e-6, 1.0))
    return w


def run_bands(fn: Callable[[Band], dict[str, np.ndarray]], height: int, rows: int,
              overlap: int = DEFAULT_OVERLAP, discrete: tuple[str, ...] = ("components",)) -> dict[str, np.ndarray]:
    """Call ``fn(band)`` for each :class:`Band` (it returns maps of ``band.y1 - band.y0`` rows, any trailing
    shape) and blend them into full-height maps (in place: one band-sized float64 product per map and band)."""
    acc: dict[str, np.ndarray] = {}
    wsum = np.zeros(height)
    best_w = np.full(height, -1.0)
    for b in plan_bands(height, rows, overlap):
        _blend(fn(b), b, height, overlap, discrete, acc, wsum, best_w)
    out = {}
    for k, a in acc.items():
        if k in discrete:
            out[k] = a
        else:
            a /= wsum.reshape(-1, *([1] * (a.ndim - 1)))
            out[k] = a.astype(np.float32)
    return out


def maps_maybe_banded(fn: Callable[[int, int, tuple[int, int] | None], dict[str, np.ndarray]], height: int,
                      rows: int | None, overlap: int, discrete: tuple[str, ...] = ("components",)
                      ) -> tuple[dict[str, np.ndarray], dict[str, object], int]:
    """A predictor's maps of a whole image, or of full-width bands of ``rows`` rows when ``rows`` is below
    ``height`` (:func:`run_bands`). ``fn(y0, y1, core)`` computes rows ``y0:y1``; ``core`` is the band's own rows
    relative to ``y0`` (None for the whole image). Returns the maps, the ``tiling`` meta (empty when not banded)
    and the number of calls."""
    calls = 0

    def one(y0: int, y1: int, core: tuple[int, int] | None) -> dict[str, np.ndarray]:
        nonlocal calls
        calls += 1
        return fn(y0, y1, core)

    if not rows or rows >= height:
        return one(0, height, None), {}, calls
    maps = run_bands(lambda b: one(b.y0, b.y1, (b.c0 - b.y0, b.c1 - b.y0)), height, rows, overlap=overlap,
                     discrete=discrete)
    meta = {"tiling": {"bands": calls, "core_rows": rows, "overlap": overlap,
                       "method": "full-width horizontal bands, linear blend over the overlap"}}
    return maps, meta, calls


def _blend(maps: dict[str, np.ndarray], b: Band, height: int, overlap: int, discrete: tuple[str, ...],
           acc: dict[str, np.ndarray], wsum: np.ndarray, best_w: np.ndarray) -> None:
    """Add one band's maps into the accumulators (weighted sums; discrete maps: the heavier band's value)."""
    w = _weights(b, height, overlap)
    sl = slice(b.y0, b.y1)
    take = w > best_w[sl]
    for k, a in maps.items():
        if a is None:
            continue
        if k not in acc:
            shape = (height, *a.shape[1:])
            acc[k] = np.zeros(shape, dtype=a.dtype if k in discrete else np.float64)
        if k in discrete:
            acc[k][sl][take] = a[take]
        else:
            prod = np.multiply(a, w.reshape(-1, *([1] * (a.ndim - 1))))  # float64, as a * w was
            acc[k][sl] += prod
    best_w[sl] = np.maximum(best_w[sl], w)
    wsum[sl] += w


def rows_for_budget(width: int, height: int, bytes_for: Callable[[int, int], int], limit: int,
                    overlap: int = DEFAULT_OVERLAP, min_rows: int = 64) -> int | None:
    """Largest core height whose band (core + 2 overlaps) fits ``limit`` by the estimate ``bytes_for(w, h)``;
    ``height`` if the whole image fits; None if not even ``min_rows`` fits."""
    if bytes_for(width, height) <= limit:
        return height
    lo, hi = min_rows, height
    if bytes_for(width, min_rows + 2 * overlap) > limit:
        return None
    while hi - lo > 16:
        mid = (lo + hi) // 2
        if bytes_for(width, mid + 2 * overlap) <= limit:
            lo = mid
        else:
            hi = mid
    return lo
