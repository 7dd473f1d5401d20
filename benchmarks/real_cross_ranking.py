"""Cross ranking on a KITTI 2015 frame (a diagnostic for reporting only: nothing is chosen from it).

    python benchmarks/real_cross_ranking.py KITTI_ROOT FRAME WEIGHTS_A WEIGHTS_B [--json OUT.json]

KITTI_ROOT as for ``stereo-unc eval --dataset kitti2015 --root`` (FRAME e.g. 000046_10). Spearman of each model's
total variance against each model's |error| on the frame's GT pixels, at eval's disparity range. With the
same errors, a lower row means that model's uncertainty ranks worse; with the same uncertainty, a lower column
means that model's errors are harder to rank. The synthetic counterpart is ``synthetic_uncertainty.py --cross``.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from stereo_unc.data.datasets import open_dataset
from stereo_unc.evaluation.evaluate import default_max_disp
from stereo_unc.evaluation.uncertainty_metrics import spearman
from stereo_unc.inference.predictor import Predictor


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("root")
    ap.add_argument("frame")
    ap.add_argument("weights", nargs=2)
    ap.add_argument("--json", default="")
    args = ap.parse_args()
    torch.set_num_threads(2)
    by_name = {s.name: s for s in open_dataset("kitti2015", args.root)}
    if args.frame not in by_name:
        ap.error(f"no frame {args.frame!r} under {args.root} (have: {', '.join(sorted(by_name))})")
    s = by_name[args.frame]
    left, right, gt = s.left, s.right, s.gt
    ok = np.isfinite(gt) & (gt > 0)
    max_disp, _ = default_max_disp("kitti2015", s)
    err, unc = [], []
    for w in args.weights:
        p = Predictor(w).predict(left, right, max_disp=max_disp)
        err.append(np.abs(p.disparity - gt)[ok])
        unc.append((p.epistemic + p.aleatoric)[ok])
    out = {f"u{i}-e{j}": spearman(unc[i], err[j]) for i in range(2) for j in range(2)}
    for i, w in enumerate(args.weights):
        print(f"{i}: {w}")
    print(" ".join(f"{k} {v:.3f}" for k, v in out.items()))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"weights": args.weights, "frame": args.frame, **out}, f, indent=1)


if __name__ == "__main__":
    main()
