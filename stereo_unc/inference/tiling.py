"""Run a model on horizontal bands of an image and blend the bands without seams.

STTR attends along whole rows and the cost-volume models search along rows, so bands of full rows keep
every match inside one band: only the vertical context of the convolutions is cut, and ``overlap`` rows on
each side give it back. Bands are blended with linear weights over the overlap (1 in a band's core,
falling to ~0 at its cut edges, 1 at the image's own top and bottom); discrete maps (the component index)
take the value of the band with the larger weight. Measured: see tests/test_tiling.py (tiled vs untiled).
"""

from __future__ import annotations

import contextlib
import contextvars
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

DEFAULT_OVERLAP = 48
#: Between bands, free heap memory is given back to the kernel once the process holds more than this fraction
#: of the memory budget (:func:`memory_budget`): at 2964x1988 with 4 GB, after every band.
RELEASE_FRACTION = 0.25

_BUDGET: contextvars.ContextVar[int | None] = contextvars.ContextVar("stereo_unc_band_budget", default=None)


@dataclass(frozen=True)
class TilePlan:
    """How to tile one image: bands of ``rows`` core rows with ``overlap`` rows of context on each side;
    ``budget``: the memory (bytes) the plan was made for, see :func:`memory_budget`."""

    rows: int
    overlap: int
    budget: int | None = None


@contextlib.contextmanager
def memory_budget(limit: int | None) -> Iterator[None]:
    """Within this block, :func:`run_bands` keeps the process within ``limit`` bytes (None: no limit).

    With glibc keeping freed blocks for reuse (stereo_unc.cli.app.tune_malloc), a band's tensors come out of
    the heap the previous band freed, but the holes left between long-lived allocations do not fit the next
    band's tensors exactly, so part of them goes on top: measured on 2964x1988 (bands of 432 rows, 4 GB
    budget), the heap grew by a few hundred MB per band (5.8 GB after 14 bands; 2.5 GB with glibc's defaults,
    which map and unmap every large tensor). So between bands, when the resident size is above
    :data:`RELEASE_FRACTION` of ``limit``, :func:`release_free_memory` hands the free pages back to the kernel
    (each band then faults its pages in once, instead of once per tensor); small tiled images keep their heap.
    stereo_unc.inference.run does the same after the last band, before the writer's threads (which have their
    own heaps) start."""
    token = _BUDGET.set(limit)
    try:
        yield
    finally:
        _BUDGET.reset(token)


def resident_bytes() -> int | None:
    """This process's resident set size now (Linux /proc; None elsewhere)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError, AttributeError):
        return None


def release_free_memory() -> bool:
    """Give the heap's free pages back to the kernel (glibc ``malloc_trim(0)``); False where there is none."""
    try:
        import ctypes

        return bool(ctypes.CDLL(None).malloc_trim(0))
    except (OSError, AttributeError):
        return False


def release_if_over(limit: int | None = None) -> bool:
    """:func:`release_free_memory` when this process holds more than :data:`RELEASE_FRACTION` of ``limit``
    (default: the :func:`memory_budget` in force; None: nothing). True when it released."""
    limit = _BUDGET.get() if limit is None else limit
    if limit is None:
        return False
    rss = resident_bytes()
    return rss is not None and rss > RELEASE_FRACTION * limit and release_free_memory()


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
    shape) and blend them into full-height maps.

    The tallest band is computed first (:func:`band_order`) and its maps are kept until its turn: the blend is
    done in top-to-bottom order as before, so the result does not depend on the order. Each later band then
    fits into the memory the tallest one freed (with glibc keeping freed blocks, see
    stereo_unc.cli.app.tune_malloc); top-to-bottom, the short first band left holes too small for the second and
    the heap grew by a band's worth. Blending is in place: one band-sized float64 product per map and band."""
    bands = plan_bands(height, rows, overlap)
    order = band_order(bands)
    acc: dict[str, np.ndarray] = {}
    wsum = np.zeros(height)
    best_w = np.full(height, -1.0)
    early: dict[int, dict[str, np.ndarray]] = {}
    nxt = 0  # the next band to blend, top to bottom
    for k, i in enumerate(order):
        if k:
            release_if_over()
        early[i] = fn(bands[i])
        while nxt in early:
            _blend(early.pop(nxt), bands[nxt], height, overlap, discrete, acc, wsum, best_w)
            nxt += 1
    out = {}
    for k, a in acc.items():
        if k in discrete:
            out[k] = a
        else:
            a /= wsum.reshape(-1, *([1] * (a.ndim - 1)))
            out[k] = a.astype(np.float32)
    return out


def band_order(bands: list[Band]) -> list[int]:
    """Indices of ``bands`` in the order to compute them: the tallest first (the topmost of equals), then the
    others top to bottom."""
    if not bands:
        return []
    first = max(range(len(bands)), key=lambda i: (bands[i].y1 - bands[i].y0, -i))
    return [first, *(i for i in range(len(bands)) if i != first)]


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
