"""Allocation churn (issue 22): the CLI's glibc malloc settings, and the inference paths that reuse buffers.

The settings are checked by what they do (a 64 MB block comes from the heap instead of its own mmap), not by
timing; the buffer-reusing paths must give the same bits as the differentiable ones.
"""

from __future__ import annotations

import ctypes
import json
import os
import subprocess
import sys

import numpy as np
import pytest

#: shared by the subprocess scripts: mapped_bytes(n) = how much glibc mmapped for one malloc(n) (freed again)
_MALLINFO = r"""
import ctypes

class MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                "fsmblks", "uordblks", "fordblks", "keepcost")]

libc = ctypes.CDLL(None)
libc.mallinfo2.restype = MallInfo2
libc.malloc.restype = ctypes.c_void_p
libc.malloc.argtypes = [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]

def mapped_bytes(n):
    before = libc.mallinfo2().hblkhd
    p = libc.malloc(n)
    grew = libc.mallinfo2().hblkhd - before
    libc.free(p)
    return grew
"""

_PROBE = _MALLINFO + r"""
import json, sys
from stereo_unc.cli import app
if sys.argv[1] == "main":
    try:
        app.main(["--version"])
    except SystemExit:
        pass
    tuned = dict(app.MALLOC_TUNING)
else:
    tuned = app.tune_malloc()

mmapped = mapped_bytes(64 << 20)
print(json.dumps({"tuned": tuned, "mmapped": mmapped}))
"""


def _glibc_with_mallinfo2() -> bool:
    try:
        libc = ctypes.CDLL(None)
        return bool(libc.gnu_get_libc_version and libc.mallinfo2)
    except (OSError, AttributeError):
        return False


needs_glibc = pytest.mark.skipif(not _glibc_with_mallinfo2(), reason="glibc >= 2.33 (mallinfo2) only")


def _probe(mode: str, **env: str) -> dict:
    e = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_") and k not in ("GLIBC_TUNABLES",
                                                                                         "STEREO_UNC_MALLOC")}
    e.update(env)
    r = subprocess.run([sys.executable, "-c", _PROBE, mode], capture_output=True, text=True, env=e, timeout=120)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


@needs_glibc
def test_cli_main_sets_the_thresholds_and_big_blocks_come_from_the_heap():
    from stereo_unc.cli import app

    got = _probe("main")
    assert got["tuned"] == {"M_MMAP_THRESHOLD": app.MMAP_THRESHOLD, "M_TRIM_THRESHOLD": app.TRIM_THRESHOLD}
    assert got["mmapped"] == 0  # the 64 MB block is heap memory: freeing it keeps it for the next tensor


@needs_glibc
def test_without_the_setting_glibc_maps_a_big_block_of_its_own():
    got = _probe("tune", STEREO_UNC_MALLOC="default")
    assert got["tuned"] == {}
    assert got["mmapped"] >= 64 << 20


@needs_glibc
def test_a_threshold_the_user_set_is_left_alone():
    got = _probe("tune", MALLOC_MMAP_THRESHOLD_=str(1 << 20))
    assert "M_MMAP_THRESHOLD" not in got["tuned"] and "M_TRIM_THRESHOLD" in got["tuned"]
    assert got["mmapped"] >= 64 << 20  # the user's 1 MB threshold is in force


_PREFAULT = r"""
import ctypes, json
from stereo_unc.cli import app

def resident_bytes():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096

class MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                "fsmblks", "uordblks", "fordblks", "keepcost")]

libc = ctypes.CDLL(None)
libc.mallinfo2.restype = MallInfo2
off = app.prefault_heap(64 << 20)  # before tune_malloc: nothing happens
off()
app.tune_malloc()
before = resident_bytes()
done = app.prefault_heap(256 << 20)
done(complete=True)
done()  # idempotent
r0 = resident_bytes()
early = app.prefault_heap(2 << 30)
early()  # stops at the thread's next chunk instead of paging in 2 GB first
early_grew = resident_bytes() - r0
after = resident_bytes()
print(json.dumps({"grew": after - before, "free_in_heap": libc.mallinfo2().fordblks, "off_is_noop": off() is None,
                  "early_grew": early_grew}))
"""


@needs_glibc
def test_prefaulted_heap_stays_resident_for_the_first_tensors():
    r = subprocess.run([sys.executable, "-c", _PREFAULT], capture_output=True, text=True, timeout=120,
                       env={k: v for k, v in os.environ.items() if k != "STEREO_UNC_MALLOC"})
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert got["grew"] >= 200 << 20  # written by the thread: resident now
    assert got["free_in_heap"] >= 250 << 20  # freed into the heap, not given back: the next tensors reuse it
    assert got["early_grew"] < 1 << 30  # stopped well before its 2 GB were paged in


def test_prefault_size_from_the_png_header(tmp_path):
    from stereo_unc.cli.predict import PREFAULT_BYTES_PER_PX, prefault_bytes
    from stereo_unc.io.images import write_png

    p = tmp_path / "l.png"
    write_png(p, np.zeros((40, 50, 3), np.uint8))
    assert prefault_bytes(str(p), "default", "cpu") == PREFAULT_BYTES_PER_PX["torch"] * 40 * 50
    assert prefault_bytes(str(p), "default", "cpu", "lite") == PREFAULT_BYTES_PER_PX["lite"] * 40 * 50
    assert prefault_bytes(str(p), "sgbm", "cpu") == 0 and prefault_bytes(str(p), "default", "cuda") == 0
    assert prefault_bytes(str(tmp_path), "default", "cpu") == 0  # a directory, a glob: not worth guessing
    (tmp_path / "x.jpg").write_bytes(b"\xff\xd8\xff" + bytes(40))
    assert prefault_bytes(str(tmp_path / "x.jpg"), "default", "cpu") == 0
    import struct

    big = tmp_path / "big.png"  # only the header is read: a 2964x1988 PNG signature + IHDR is enough
    big.write_bytes(b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + struct.pack(">II", 2964, 1988))
    assert prefault_bytes(str(big), "default", "cpu") == 0  # tiled: its bands reuse the heap anyway


def test_tiled_plan_allows_for_the_kept_heap(monkeypatch, tmp_path):
    """With freed blocks kept in the heap (the CLI), a band's estimate is raised by KEPT_HEAP_SLACK."""
    import cv2

    from stereo_unc import process
    from stereo_unc.inference import memory_plan as mp
    from stereo_unc.inference.options import PredictOptions
    from stereo_unc.inference.predictor import Predictor

    img = tmp_path / "l.png"
    cv2.imwrite(str(img), np.zeros((1000, 100, 3), np.uint8))
    p = Predictor("sgbm")
    p.model = object()  # only its overlap and the estimate below are read
    monkeypatch.setattr(Predictor, "tile_overlap", property(lambda self: 48))
    monkeypatch.setattr(mp, "estimate_memory", lambda pr, w, h, *a, **k: w * h * 1000)
    opts = PredictOptions(out_dir=tmp_path, max_memory_gb=(100 * 400 * 1000 + mp.WHOLE_IMAGE_BYTES * 100 * 1000)
                              / 2**30)
    monkeypatch.setattr(process, "MALLOC_TUNING", {})
    plain = mp.check_memory(p, img, opts)
    monkeypatch.setattr(process, "MALLOC_TUNING", {"M_TRIM_THRESHOLD": -1})
    kept = mp.check_memory(p, img, opts)
    assert plain is not None and kept is not None
    assert (plain.rows + 96) * 100 * 1000 <= 100 * 400 * 1000
    assert (kept.rows + 96) * 100 * 1000 * mp.KEPT_HEAP_SLACK <= 100 * 400 * 1000 and kept.rows < plain.rows
