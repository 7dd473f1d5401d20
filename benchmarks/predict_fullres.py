"""Full-resolution Middlebury-size prediction (2964x1988) in bounded memory: wall, CPU, page faults and peak RSS.

    python benchmarks/predict_fullres.py [--weights default] [--max-memory GB] [--max-disp 256] [--upscale 4]
                                         [--reference DIR] [--current DIR] [--repeats 1]

The pair is the bundled Motorcycle pair resized to 741x497 times ``--upscale`` (4: 2964x1988, disparities x4, up to
~250 px; 2 for quicker iterations), run through the real ``stereo-unc predict`` in a child process. The child's
user / system CPU time, minor page faults and peak RSS (``ru_maxrss``) come from ``wait4`` on it; the stage times
from its ``--json`` record. ``--reference DIR`` also runs the code in DIR (a directory holding a ``stereo_unc``
package, e.g. ``git archive HEAD | tar -x -C DIR``) through ``PYTHONPATH``, alternating with the current code
(``--current DIR``: another tree instead of the installed one), so that machine load affects both alike.
``--max-memory`` is passed only when given (default: the tool's own, 4 GB). Writes
benchmarks/results/predict_fullres.json.

Targets (issue 22): <= 60 s wall, system time < 15 % of user time, <= 4 GB peak at 2964x1988.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2

from stereo_unc.io.atomic import atomic_write_text

TARGETS = {"wall_s": 60.0, "sys_over_user": 0.15, "peak_rss_gb": 4.0}


def _env(tree: str | None) -> dict[str, str]:
    env = dict(os.environ)
    if tree:
        env["PYTHONPATH"] = os.pathsep.join([str(Path(tree).resolve()), *filter(None, [env.get("PYTHONPATH")])])
    return env


def run_once(tree: str | None, lp: Path, rp: Path, d: Path, a: argparse.Namespace) -> dict[str, Any]:
    """One ``stereo-unc predict`` child: its wall time, rusage and record."""
    out, rec_path = d / "out", d / "rec.json"
    rec_path.unlink(missing_ok=True)
    cmd = [sys.executable, "-m", "stereo_unc", "predict", str(lp), str(rp), "-o", str(out), "--overwrite",
           "--weights", a.weights, "--max-disp", str(a.max_disp), "--threads", str(a.threads), "--json", str(rec_path)]
    if a.max_memory is not None:
        cmd += ["--max-memory", str(a.max_memory)]
    t = time.perf_counter()
    # run from the temporary folder: ``python -m`` puts the working directory first on sys.path, and a checkout's
    # own stereo_unc there would shadow the reference tree on PYTHONPATH
    proc = subprocess.Popen(cmd, env=_env(tree), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            cwd=str(d))
    assert proc.stderr is not None
    err = proc.stderr.read()
    _, status, ru = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t
    rc = os.waitstatus_to_exitcode(status)
    proc.returncode = rc
    rec = json.loads(rec_path.read_text()) if rc == 0 and rec_path.exists() else {}
    files = sorted(p.name for p in out.iterdir()) if out.exists() else []
    return {"returncode": rc, "stderr": err[-500:], "wall_s": wall, "user_s": ru.ru_utime, "sys_s": ru.ru_stime,
            "sys_over_user": ru.ru_stime / max(ru.ru_utime, 1e-9), "minflt": ru.ru_minflt, "majflt": ru.ru_majflt,
            "peak_rss_gb": ru.ru_maxrss * 1024 / 2**30, "files": files, "tiling": rec.get("tiling"),
            "timings_s": rec.get("timings_s")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", default="default")
    ap.add_argument("--max-memory", type=float, default=None)
    ap.add_argument("--max-disp", type=int, default=256)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--upscale", type=int, default=4, help="size = 741x497 times this (4: 2964x1988)")
    ap.add_argument("--reference", default=None, help="a tree holding the reference stereo_unc (run alternately)")
    ap.add_argument("--current", default=None, help="run this tree as the current code instead of the installed")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "predict_fullres.json"))
    a = ap.parse_args()
    from stereo_unc.data.samples import motorcycle
    from stereo_unc.io.images import write_png

    left, right = (x[:497] for x in motorcycle())
    size = (741 * a.upscale, 497 * a.upscale)
    variants = ([("reference", a.reference)] if a.reference else []) + [("current", a.current)]
    runs: dict[str, list[dict[str, Any]]] = {n: [] for n, _ in variants}
    with tempfile.TemporaryDirectory() as d:
        lp, rp = Path(d) / "im0.png", Path(d) / "im1.png"
        write_png(lp, cv2.resize(left, size, interpolation=cv2.INTER_CUBIC))
        write_png(rp, cv2.resize(right, size, interpolation=cv2.INTER_CUBIC))
        for i in range(a.repeats):
            for name, tree in variants:
                r = run_once(tree, lp, rp, Path(d), a)
                runs[name].append(r)
                print(f"  {name:9s} run {i + 1}: rc {r['returncode']} {r['wall_s']:.1f} s wall, {r['user_s']:.1f} s "
                      f"user, {r['sys_s']:.1f} s sys, {r['minflt'] / 1e6:.2f} M minor faults, "
                      f"{r['peak_rss_gb']:.2f} GB peak", file=sys.stderr)
    res: dict[str, Any] = {"size": list(size), "weights": a.weights, "max_memory_gb": a.max_memory,
                           "max_disp": a.max_disp, "threads": a.threads, "repeats": a.repeats, "targets": TARGETS,
                           "machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
                           "load_average": os.getloadavg()}
    for name, tree in variants:
        best = min(runs[name], key=lambda r: r["wall_s"])
        res[name] = {"tree": str(Path(tree).resolve()) if tree else "installed", **best, "runs": runs[name]}
    atomic_write_text(Path(a.out), json.dumps(res, indent=2) + "\n", overwrite=True)
    keys = ("returncode", "wall_s", "user_s", "sys_s", "sys_over_user", "minflt", "peak_rss_gb")
    print(f"stereo-unc predict {size[0]}x{size[1]}, {a.weights}, --threads {a.threads} (fastest of {a.repeats}; "
          f"load avg {res['load_average'][0]:.1f})")
    print(f"{'':16s}" + "".join(f"{n:>14s}" for n, _ in variants))
    for k in keys:
        vals = [res[n][k] for n, _ in variants]
        print(f"{k:16s}" + "".join(f"{v:>14.0f}" if k == "minflt" else f"{v:>14.3f}" if isinstance(v, float)
                                   else f"{v!s:>14s}" for v in vals))
    for n, _ in variants:
        print(f"{n}: tiling {res[n]['tiling']}, timings {res[n]['timings_s']}")
    print(f"targets: {TARGETS}")


if __name__ == "__main__":
    main()
