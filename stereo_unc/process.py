"""The process itself: tuning for a command-line run (glibc's allocator, heap paged in ahead, a quiet garbage
collector) and the one place that reads the Linux ``/proc`` files (memory, peak RSS, CPU model, process age).

None of the tuning is done by importing the package: the console script (stereo_unc.cli.app.main) and ``predict``
call it, and library users may call it first thing in their own process. The ``/proc`` readers return ``None``
(or ``False``) where the file or field is missing (other systems, restricted containers).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable

#: Set to ``default`` to keep glibc's own allocator settings (see :func:`tune_malloc`).
MALLOC_ENV = "STEREO_UNC_MALLOC"
#: Allocations below this many bytes come from the heap, not from their own mmap (glibc ``M_MMAP_THRESHOLD``).
MMAP_THRESHOLD = 1 << 30
#: Free memory at the top of the heap is returned to the kernel only above this (glibc ``M_TRIM_THRESHOLD``);
#: -1: never (mallopt(3): "disables trimming completely"), so the next image's (or band's) tensors reuse it.
TRIM_THRESHOLD = -1
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # mallopt parameter numbers (malloc.h)
#: What :func:`tune_malloc` set in this process: {"M_MMAP_THRESHOLD": bytes, "M_TRIM_THRESHOLD": bytes}.
MALLOC_TUNING: dict[str, int] = {}


def tune_malloc() -> dict[str, int]:
    """Keep large freed blocks inside the process (glibc only; called first by :func:`main`).

    glibc serves every allocation above ``M_MMAP_THRESHOLD`` (128 KB, raised dynamically to at most 32 MB) with
    its own ``mmap`` and gives it back with ``munmap`` when it is freed, and trims the heap top above
    ``M_TRIM_THRESHOLD``. PyTorch on CPU allocates and frees tensors of tens to hundreds of MB in every layer, so
    every one of them was fresh memory: a page fault and a kernel page-zeroing per 4 KB page (1.2 million faults
    for one 741x497 prediction, 62 million and more system than user time at 2964x1988). Both thresholds are
    set with ``mallopt`` (:data:`MMAP_THRESHOLD` 1 GB; :data:`TRIM_THRESHOLD` never), so freed tensors are
    reused from the heap, also from one band of a tiled image to the next (2964x1988 with the default, 4 bands, 2
    threads: 0.87 M minor faults and system time 5 % of user time, against 14.4 M and 37 % for the previous code,
    which mapped each band's large blocks afresh, in the same benchmarks/predict_fullres.py run). The price is
    peak memory: holes between live blocks do not always fit the next tensor, so the heap ends up larger than the
    most memory in use at once (measured +40 % for one 741x497 prediction), which the memory plan of tiled images
    allows for (stereo_unc.inference.memory_plan.KEPT_HEAP_SLACK). ``mallopt`` acts on the
    running process (the ``MALLOC_*_`` environment variables are read only at process start). A threshold the user set
    (``MALLOC_MMAP_THRESHOLD_`` / ``MALLOC_TRIM_THRESHOLD_`` or ``GLIBC_TUNABLES``) is left alone, and
    ``STEREO_UNC_MALLOC=default`` turns this off. The Python API does not call it (it would change the
    allocator of the caller's process); call it first thing to get the same behaviour.

    Returns (and records in :data:`MALLOC_TUNING`) what was set; empty when nothing was (not glibc, turned off).
    """
    if os.environ.get(MALLOC_ENV, "").strip().lower() == "default":
        return {}
    try:
        import ctypes

        ctypes.CDLL(None).gnu_get_libc_version  # noqa: B018 - glibc only: other C libraries' mallopt differ
    except (OSError, AttributeError):
        return {}
    tunables = os.environ.get("GLIBC_TUNABLES", "")
    done: dict[str, int] = {}
    for name, param, value, env, tunable in (
            ("M_MMAP_THRESHOLD", _M_MMAP_THRESHOLD, MMAP_THRESHOLD, "MALLOC_MMAP_THRESHOLD_", "mmap_threshold"),
            ("M_TRIM_THRESHOLD", _M_TRIM_THRESHOLD, TRIM_THRESHOLD, "MALLOC_TRIM_THRESHOLD_", "trim_threshold")):
        if env in os.environ or f"glibc.malloc.{tunable}" in tunables:
            continue
        if _mallopt(param, value):
            done[name] = value
    MALLOC_TUNING.update(done)
    return done


def _mallopt(param: int, value: int) -> bool:
    import ctypes

    try:
        fn = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    fn.argtypes, fn.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return fn(param, value) == 1


#: bytes :func:`prefault_heap` pages in per ``memset`` call (the granularity at which it stops when asked)
PREFAULT_CHUNK = 16 << 20


def prefault_heap(nbytes: int) -> Callable[..., None]:
    """Touch ``nbytes`` of fresh heap on a background thread; the returned function waits for it and frees them.

    A first prediction's tensors land on fresh memory: every 4 KB page a page fault and a kernel page-zeroing
    (about 200 000 faults, 0.4-0.9 s of CPU, for the default at 741x497), paid while the network runs. The CLI
    knows the image size before it imports torch (1-1.5 s on one core, the other idle), so :mod:`predict`
    allocates the memory the prediction will need first (``malloc``, heap: below :data:`MMAP_THRESHOLD`) and lets
    a thread write it (``memset`` releases the GIL) meanwhile; once freed, it stays resident at the top of the heap
    (below :data:`TRIM_THRESHOLD`) and the network's tensors reuse it without faults. The same work, on the idle
    core. The returned function stops the thread at its next chunk (:data:`PREFAULT_CHUNK`) rather than waiting
    for all of it (``complete=True``: waits for all): the lite runtime imports in 0.2 s, well before 2 KB per
    pixel are paged in, and a whole-block wait cost its cold run 0.3-0.5 s. Does nothing (returns a no-op) unless
    :func:`tune_malloc` is in force, or for ``nbytes`` <= 0."""
    def nothing(complete: bool = False) -> None:
        return None

    trim = MALLOC_TUNING.get("M_TRIM_THRESHOLD", 0)  # -1: never trimmed
    if nbytes <= 0 or MALLOC_TUNING.get("M_MMAP_THRESHOLD", 0) <= nbytes or 0 <= trim <= nbytes:
        return nothing
    import ctypes
    import threading

    libc = ctypes.CDLL(None)
    libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
    libc.free.restype, libc.free.argtypes = None, [ctypes.c_void_p]
    ptr = libc.malloc(nbytes)
    if not ptr:
        return nothing
    stop = threading.Event()

    def touch() -> None:  # PREFAULT_CHUNK at a time, so that finish() never waits for more than one chunk
        for off in range(0, nbytes, PREFAULT_CHUNK):
            if stop.is_set():
                return
            ctypes.memset(ptr + off, 0, min(PREFAULT_CHUNK, nbytes - off))

    worker = threading.Thread(target=touch, name="stereo-unc-prefault", daemon=True)
    worker.start()
    state = {"ptr": ptr}

    def finish(complete: bool = False) -> None:
        if not complete:
            stop.set()  # what is not paged in by now faults in during the prediction, as without the prefault
        worker.join()
        if state["ptr"]:
            libc.free(state["ptr"])
            state["ptr"] = None

    return finish


def quiet_gc() -> None:
    """Pause the cyclic garbage collector while a command imports torch and loads its weights.

    ``import torch`` creates about a million Python objects; the collections that their allocation triggers
    (two full ones and hundreds of young ones, each walking every live object) cost 0.1-0.4 s of a 3 s cold
    ``predict``, and one more full collection, 0.1 s, hit whichever import came next. :func:`settle_gc` then
    freezes what exists (``gc.freeze``: later collections skip those long-lived objects, and the little cyclic
    garbage that imports leave stays with them) and turns the collector back on, so a long folder run collects
    as usual. Only the console script does this (:func:`main` with ``argv`` None)."""
    import gc

    gc.disable()


def settle_gc() -> None:
    """End :func:`quiet_gc`: move every object alive now to the permanent generation and re-enable the collector
    (idempotent; a no-op when the collector is already on)."""
    import gc

    if not gc.isenabled():
        gc.freeze()
        gc.enable()


# ------------------------------------------------------------------------------------------- /proc readers


def proc_status_kib(field: str) -> int | None:
    """A ``kB`` field of ``/proc/self/status`` (``VmRSS``: resident now, ``VmHWM``: peak resident), or None."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def reset_peak_rss() -> bool:
    """Reset the process's peak RSS (``VmHWM``) to its current RSS (writes 5 to ``/proc/self/clear_refs``).

    Returns whether it could (False: not Linux, or not allowed)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def meminfo_available() -> int | None:
    """Memory the kernel estimates is available for new allocations (``MemAvailable`` of ``/proc/meminfo``),
    in bytes, or None."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def cpu_model_name() -> str | None:
    """The first ``model name`` of ``/proc/cpuinfo`` (e.g. ``Intel(R) Xeon(R) ...``), or None."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except (OSError, IndexError):
        return None
    return None


def process_age() -> float | None:
    """Seconds since this process started (``starttime`` of ``/proc/self/stat`` against the boot-time clock,
    10 ms resolution), or None."""
    try:
        with open("/proc/self/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        start = int(fields[19]) / os.sysconf("SC_CLK_TCK")  # field 22, starttime, in clock ticks after boot
        return max(0.0, time.clock_gettime(time.CLOCK_BOOTTIME) - start)
    except (OSError, ValueError, IndexError, AttributeError):
        return None
