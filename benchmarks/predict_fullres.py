"""Full-resolution Middlebury-size prediction (2964x1988) in bounded memory: peak RSS and wall time.

    python benchmarks/predict_fullres.py [--weights default] [--max-memory 4] [--max-disp 320]

The pair is the bundled Motorcycle pair upsampled x4 (disparities x4, up to ~250 px), run through the real
``stereo-unc predict`` in a child process; peak RSS is the child's ru_maxrss. Writes
benchmarks/results/predict_fullres.json.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2

from stereo_unc.io.atomic import atomic_write_text


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--weights", default="default")
    ap.add_argument("--max-memory", type=float, default=4.0)
    ap.add_argument("--max-disp", type=int, default=256)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "predict_fullres.json"))
    a = ap.parse_args()
    from stereo_unc.data.samples import motorcycle
    from stereo_unc.io.images import write_png

    left, right = motorcycle()
    size = (2964, 1988)
    with tempfile.TemporaryDirectory() as d:
        lp, rp = Path(d) / "im0.png", Path(d) / "im1.png"
        write_png(lp, cv2.resize(left, size, interpolation=cv2.INTER_CUBIC))
        write_png(rp, cv2.resize(right, size, interpolation=cv2.INTER_CUBIC))
        out = Path(d) / "out"
        cmd = [sys.executable, "-m", "stereo_unc", "predict", str(lp), str(rp), "-o", str(out), "--weights",
               a.weights, "--max-memory", str(a.max_memory), "--max-disp", str(a.max_disp), "--threads",
               str(a.threads), "--json", str(Path(d) / "rec.json")]
        t = time.perf_counter()
        r = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.perf_counter() - t
        peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024
        rec = json.loads((Path(d) / "rec.json").read_text()) if r.returncode == 0 else {}
        files = sorted(p.name for p in out.iterdir()) if out.exists() else []
    res = {"size": list(size), "weights": a.weights, "max_memory_gb": a.max_memory, "returncode": r.returncode,
           "stderr": r.stderr[-500:], "wall_s": wall, "peak_rss_gb": peak / 2**30, "files": files,
           "tiling": rec.get("tiling"), "timings_s": rec.get("timings_s"), "target_peak_gb": 6.0}
    atomic_write_text(Path(a.out), json.dumps(res, indent=2) + "\n", overwrite=True)
    print(json.dumps({k: res[k] for k in ("returncode", "wall_s", "peak_rss_gb", "tiling")}, indent=1))


if __name__ == "__main__":
    main()
