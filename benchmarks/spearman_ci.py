"""How precisely one real pair measures the Spearman target: spatial block-bootstrap intervals.

    python benchmarks/spearman_ci.py --weights W [--weights W2 ...] --dataset kitti2015 --root DIR \
        [--dataset middlebury2014 --root DIR] [--ref W0] [--block 32] [--n-boot 500] [--json OUT.json]

For every weights and every sample of each dataset, the pixels ``stereo-unc eval`` scores (finite GT, holes
filled as the benchmark does, eval's default disparity range) give Spearman(uncertainty, |error|) for the total,
epistemic and aleatoric variance, each with a percentile interval from resampling ``block x block`` tiles
(``stereo_unc.evaluation.uncertainty_metrics.spearman_block_ci``). The point values equal eval's. With
``--ref W0`` every other weights also gets the paired difference rho - rho(W0) with its interval (the same tiles
drawn for both, pixels valid in both). A report of
measurement precision only: nothing is chosen from it.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from stereo_unc.cli.common import emit_json
from stereo_unc.evaluation.evaluate import (
    dataset_key,
    default_max_disp,
    metric_disparity,
    open_samples,
    uncertainty_pixels,
)
from stereo_unc.evaluation.uncertainty_metrics import spearman_block_ci
from stereo_unc.inference.predictor import Predictor


def eval_maps(pred: object, gt: np.ndarray) -> dict[str, np.ndarray]:
    """|error| and the three variances on eval's pixels (NaN elsewhere) of one prediction."""
    est, g, maps, ok = uncertainty_pixels(metric_disparity(pred), gt, pred.aleatoric, pred.epistemic)
    maps = {**maps, "err": np.abs(est.astype(np.float64) - g.astype(np.float64))}
    return {k: np.where(ok, np.asarray(v, dtype=np.float64), np.nan) for k, v in maps.items()}


def _fmt(v: dict[str, float]) -> str:
    s = f"{v['rho']:.3f} [{v['lo']:.3f}, {v['hi']:.3f}]"
    return s + (f" diff {v['diff']:+.3f} [{v['diff_lo']:+.3f}, {v['diff_hi']:+.3f}]" if "diff" in v else "")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--weights", action="append", required=True)
    ap.add_argument("--ref", default="", help="weights to pair every --weights with (difference intervals)")
    ap.add_argument("--dataset", action="append", required=True)
    ap.add_argument("--root", action="append", required=True)
    ap.add_argument("--block", type=int, default=32)
    ap.add_argument("--n-boot", type=int, default=500)
    ap.add_argument("--json", default="")
    args = ap.parse_args()
    if len(args.dataset) != len(args.root):
        ap.error("give one --root per --dataset")
    torch.set_num_threads(2)
    names = ([args.ref] if args.ref else []) + [w for w in args.weights if w != args.ref]
    predictors = {w: Predictor(w) for w in names}
    out: list[dict] = []
    for ds, root in zip(args.dataset, args.root, strict=True):
        key = dataset_key(ds)
        for s in open_samples(ds, root):
            md, _ = default_max_disp(key, s)
            ref = None
            for w in names:
                m = eval_maps(predictors[w].predict(s.left, s.right, max_disp=md, keep_params=False), s.gt)
                res = {k: spearman_block_ci(m[k], m["err"], block=args.block, n_boot=args.n_boot,
                                            ref=None if ref is None or w == args.ref else (ref[k], ref["err"]))
                       for k in ("total", "epistemic", "aleatoric")}
                if w == args.ref:
                    ref = m
                out.append({"weights": w, "ref": args.ref if w != args.ref else "", "dataset": key,
                            "sample": s.name, **res})
                print(f"{w} {key} {s.name} " + " | ".join(f"{k} {_fmt(v)}" for k, v in res.items())
                      + f"  ({int(res['total']['n_blocks'])} tiles of {args.block} px)", flush=True)
    if args.json:
        emit_json({"block": args.block, "n_boot": args.n_boot, "ref": args.ref, "results": out}, args.json,
                  overwrite=True)


if __name__ == "__main__":
    main()
