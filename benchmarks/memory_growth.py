"""Peak memory growth of one untiled prediction per image row, the measurement behind the band estimate of
stereo_unc.inference.memory_plan.estimate_memory: the bundled pair upscaled to 2964 px wide, cropped to ``--rows``
rows, predicted once in a fresh process per size (``ru_maxrss``), at max_disp 256.

    python benchmarks/memory_growth.py [--weights default] [--rows 200 400]

Prints peak RSS per size and the growth per pixel between the first two sizes.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

WIDTH = 2964


def child(weights: str, rows: int) -> dict[str, float]:
    import resource

    import cv2

    from stereo_unc.data.samples import motorcycle
    from stereo_unc.inference.predictor import Predictor

    left, right = (cv2.resize(x[:497], (WIDTH, 1988))[:rows].copy() for x in motorcycle())
    p = Predictor(weights, threads=2)
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    p.predict(left, right, max_disp=256)
    return {"rows": rows, "base_mb": base / 1024, "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", default="default")
    ap.add_argument("--rows", type=int, nargs="+", default=[200, 400])
    ap.add_argument("--_child", type=int, default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a._child is not None:
        print(json.dumps(child(a.weights, a._child)))
        return
    res = []
    for r in a.rows:
        out = subprocess.run([sys.executable, __file__, "--weights", a.weights, "--_child", str(r)],
                             capture_output=True, text=True, check=True)
        res.append(json.loads(out.stdout.strip().splitlines()[-1]))
        print(f"{WIDTH}x{r}: base {res[-1]['base_mb']:.0f} MB, peak {res[-1]['peak_mb']:.0f} MB", flush=True)
    if len(res) >= 2:
        (r0, p0), (r1, p1) = (res[0]["rows"], res[0]["peak_mb"]), (res[1]["rows"], res[1]["peak_mb"])
        print(f"growth {(p1 - p0) * 2**20 / ((r1 - r0) * WIDTH) / 1024:.2f} KB per pixel")


if __name__ == "__main__":
    main()
