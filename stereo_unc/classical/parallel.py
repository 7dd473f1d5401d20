"""Row-chunk work spread over a few threads (numpy releases the GIL inside its loops on large arrays).

Results come back in chunk order, so sums over chunks are the same whatever the thread count.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

T = TypeVar("T")
S = TypeVar("S")

_POOL: dict[int, ThreadPoolExecutor] = {}


def available_cpus() -> int:
    """The CPUs this process may run on."""
    import os

    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def workers() -> int:
    """Threads for the chunked numpy work: OpenCV's thread count (``--threads``, else the cores it found), at most
    the CPUs this process may run on."""
    import cv2

    return max(1, min(available_cpus(), cv2.getNumThreads()))


def map_chunks(fn: Callable[[S], T], items: Sequence[S]) -> list[T]:
    """``[fn(x) for x in items]``, on :func:`workers` threads when there is more than one item."""
    n = workers()
    if n < 2 or len(items) < 2:
        return [fn(x) for x in items]
    pool = _POOL.get(n)
    if pool is None:
        pool = _POOL[n] = ThreadPoolExecutor(n, thread_name_prefix="stereo-unc-rows")
    return list(pool.map(fn, items))
