"""Cross ranking on a KITTI 2015 frame (a diagnostic for reporting only: nothing is chosen from it).

    python benchmarks/real_cross_ranking.py KITTI_ROOT FRAME WEIGHTS_A WEIGHTS_B [--params] [--json OUT.json]

KITTI_ROOT as for ``stereo-unc eval --dataset kitti2015 --root`` (FRAME e.g. 000046_10). Spearman of each model's
total variance against each model's |error| on the frame's GT pixels, at eval's disparity range. With the
same errors, a lower row means that model's uncertainty ranks worse; with the same uncertainty, a lower column
means that model's errors are harder to rank. The synthetic counterpart is ``synthetic_uncertainty.py --cross``.
``--params`` adds, per model, the spread of its MoG-EL parameters on those pixels (responsibility-weighted
alpha - 1 and nu, total variance) and the Spearman of nu with its own |error|.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from stereo_unc import mogel
from stereo_unc.cli.common import emit_json
from stereo_unc.data.datasets import open_dataset
from stereo_unc.evaluation.evaluate import default_max_disp
from stereo_unc.evaluation.uncertainty_metrics import spearman
from stereo_unc.inference.predictor import Predictor


def param_stats(params: mogel.MoGParams, ok: np.ndarray, err: np.ndarray, total: np.ndarray) -> dict[str, float]:
    """Medians / 99th percentiles of alpha - 1, nu (both weighted by the responsibilities p) and the total
    variance on the ``ok`` pixels, and Spearman(nu, |error|) there."""
    am1 = (params.p * (params.alpha - 1.0)).sum(-1).numpy()[ok]
    nu = (params.p * params.nu).sum(-1).numpy()[ok]
    return {"alpha_m1_p50": float(np.median(am1)), "alpha_m1_p99": float(np.percentile(am1, 99)),
            "nu_p50": float(np.median(nu)), "nu_p99": float(np.percentile(nu, 99)),
            "total_var_p50": float(np.median(total)), "spearman_nu": spearman(nu, err)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("root")
    ap.add_argument("frame")
    ap.add_argument("weights", nargs=2)
    ap.add_argument("--params", action="store_true", help="also report MoG-EL parameter statistics per model")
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
    err, unc, stats = [], [], []
    for w in args.weights:
        p = Predictor(w).predict(left, right, max_disp=max_disp, keep_params=args.params)
        err.append(np.abs(p.disparity - gt)[ok])
        unc.append(p.total[ok])
        if args.params:
            stats.append(param_stats(p.params, ok, err[-1], unc[-1]))
    out: dict = {f"u{i}-e{j}": spearman(unc[i], err[j]) for i in range(2) for j in range(2)}
    for i, w in enumerate(args.weights):
        print(f"{i}: {w}" + ("" if not stats else "  " + " ".join(f"{k} {v:.3g}" for k, v in stats[i].items())))
    print(" ".join(f"{k} {v:.3f}" for k, v in out.items()))
    if stats:
        out["params"] = stats
    if args.json:
        emit_json({"weights": args.weights, "frame": args.frame, **out}, args.json, overwrite=True)


if __name__ == "__main__":
    main()
