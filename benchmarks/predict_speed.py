"""Default-model latency on a 741x497 pair (the Middlebury-Q size), end to end, load excluded.

    python benchmarks/predict_speed.py [--weights default] [--threads 2] [--repeats 5]

Uses the bundled scikit-image Motorcycle pair cropped to 741x497. Writes benchmarks/results/predict_speed.json
with the median and p90 of each stage (range estimate, SGBM, network, moments) and of the whole call.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch

from stereo_unc.io.atomic import atomic_write_text


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--weights", default="default")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "predict_speed.json"))
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    from stereo_unc.data.samples import motorcycle
    from stereo_unc.inference.predictor import Predictor

    left, right = (x[:497] for x in motorcycle())
    t = time.perf_counter()
    p = Predictor(a.weights, threads=a.threads)
    load_s = time.perf_counter() - t
    p.predict(left, right)  # warm-up
    runs = [p.predict(left, right).meta["timings_s"] for _ in range(a.repeats)]
    stages = sorted({k for r in runs for k in r})
    table = {k: {"median": float(np.median([r.get(k, 0) for r in runs])),
                 "p90": float(np.percentile([r.get(k, 0) for r in runs], 90))} for k in stages}
    res = {"weights": p.describe(), "size": [741, 497], "threads": a.threads, "repeats": a.repeats,
           "load_s": load_s, "stages_s": table, "machine": platform.processor() or platform.machine(),
           "torch": torch.__version__, "target_s": 3.0}
    atomic_write_text(Path(a.out), json.dumps(res, indent=2) + "\n", overwrite=True)
    for k in stages:
        print(f"{k:10s} median {table[k]['median']:.3f} s  p90 {table[k]['p90']:.3f} s")
    print(f"load {load_s:.2f} s; total median {table['total']['median']:.2f} s (target <= 3 s)")


if __name__ == "__main__":
    main()
