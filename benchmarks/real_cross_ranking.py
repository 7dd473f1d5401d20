"""Cross ranking on a KITTI 2015 frame (a diagnostic for reporting only: nothing is chosen from it).

    python benchmarks/real_cross_ranking.py KITTI_TRAINING_DIR FRAME WEIGHTS_A WEIGHTS_B [--json OUT.json]

Spearman of each model's total variance against each model's |error| on the frame's GT pixels, at eval's KITTI
range (192). With the same errors, a lower row means that model's uncertainty ranks worse; with the same
uncertainty, a lower column means that model's errors are harder to rank. The synthetic counterpart is
``synthetic_uncertainty.py --cross``.
"""

from __future__ import annotations

import argparse
import json

import cv2
import numpy as np
import torch

from stereo_unc.evaluation.evaluate import KITTI_DEFAULT_MAX_DISP
from stereo_unc.evaluation.uncertainty_metrics import spearman
from stereo_unc.inference.predictor import Predictor
from stereo_unc.io.kitti_png import read_kitti_disp


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("root")
    ap.add_argument("frame")
    ap.add_argument("weights", nargs=2)
    ap.add_argument("--json", default="")
    args = ap.parse_args()
    torch.set_num_threads(2)
    view = {k: cv2.cvtColor(cv2.imread(f"{args.root}/{k}/{args.frame}.png"), cv2.COLOR_BGR2RGB)
            for k in ("image_2", "image_3")}
    gt = read_kitti_disp(f"{args.root}/disp_occ_0/{args.frame}.png")
    ok = np.isfinite(gt) & (gt > 0)
    err, unc = [], []
    for w in args.weights:
        p = Predictor(w).predict(view["image_2"], view["image_3"], max_disp=KITTI_DEFAULT_MAX_DISP)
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
