"""Synthetic renderer speed: pairs/s at 256x512 on one core.

Usage: python benchmarks/synth_speed.py [--n 40] [--height 256] [--width 512] [--max-disp 160]
Prints seconds per pair and pairs/s, writes benchmarks/results/synth_speed.json.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import cv2
import numpy as np

from stereo_unc.io.atomic import atomic_write_text


def main() -> None:
    """Time render_pair over n seeds after one warm-up call (texture cache)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=40)
    ap.add_argument("--height", type=int, default=256)
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--max-disp", type=float, default=160.0)
    default_out = Path(__file__).resolve().parent / "results" / "synth_speed.json"
    ap.add_argument("--out", type=Path, default=default_out)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass
    from stereo_unc.data.synthetic import SynthConfig, render_pair

    cfg = SynthConfig(height=args.height, width=args.width, max_disp=args.max_disp)
    t0 = time.perf_counter()
    render_pair(0, cfg)
    warm = time.perf_counter() - t0
    times = []
    for seed in range(1, args.n + 1):
        t = time.perf_counter()
        render_pair(seed, cfg)
        times.append(time.perf_counter() - t)
    arr = np.array(times)
    res = {
        "height": args.height, "width": args.width, "max_disp": args.max_disp, "n": args.n,
        "first_call_s": round(warm, 4),
        "mean_s_per_pair": round(float(arr.mean()), 4),
        "median_s_per_pair": round(float(np.median(arr)), 4),
        "p95_s_per_pair": round(float(np.percentile(arr, 95)), 4),
        "pairs_per_s": round(float(1.0 / arr.mean()), 2),
        "threads": 1, "python": platform.python_version(), "machine": platform.machine(),
    }
    print(f"{args.height}x{args.width}, max_disp {args.max_disp}: {res['mean_s_per_pair']:.4f} s/pair "
          f"(median {res['median_s_per_pair']:.4f}, p95 {res['p95_s_per_pair']:.4f}), "
          f"{res['pairs_per_s']:.2f} pairs/s on one core")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out, json.dumps(res, indent=1) + "\n", overwrite=True)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
