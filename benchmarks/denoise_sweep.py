"""How strong, and from which noise level, the smoothing of very noisy pairs should be (stereo_unc.inference.denoise),
chosen on the real-dev TRAIN scenes under the seeded corruption suite.

    python benchmarks/denoise_sweep.py [--corrupt noise:3,dark:3,noise:4,dark:4,noise:5,dark:5] \
        [--variant 2:7:3 --variant 3:7:3 ...] [--scenes N] --out ROWS.jsonl [--overwrite]
    python benchmarks/denoise_sweep.py --summarise ROWS.jsonl [ROWS.jsonl ...] [--thresholds 8,10,12]

For every train scene and corruption (stereo_unc.evaluation.corrupt, both views): SGBM's EPE on the pair as given
(the comparator), the default's EPE without smoothing and with each bilateral variant ``R:D:S`` (range sigma R x
the pair's noise estimate, diameter D px, space sigma S px) applied to both exposure-gained views, plus each run's
mean total variance. One JSON line per (scene, corruption). ``--summarise`` applies each threshold T post hoc
(smooth only rows whose noise estimate is >= T) and prints, per variant and T, the rows more than 10 % worse than
SGBM and the mean EPE per (kind, corruption). Predictions are deterministic, so lines of several runs (e.g. other
variants) merge by (scene, corruption).
"""

from __future__ import annotations

import argparse
from collections import defaultdict

import cv2
import numpy as np
from train_sweep import WORSE, arguments, dispatch, load_rows, row_writer, run, train_scenes


def _variant(spec: str) -> tuple[float, int, float]:
    r, d, s = spec.split(":")
    return float(r), int(d), float(s)


def sweep(a: argparse.Namespace) -> None:
    from realdev_eval import epe

    from stereo_unc.evaluation.corrupt import parse_corruptions
    from stereo_unc.inference.denoise import noise_sigma
    from stereo_unc.inference.exposure import normalise_exposure
    from stereo_unc.inference.predictor import Predictor

    sgbm = Predictor("sgbm", threads=a.threads)
    model = Predictor("default", threads=a.threads, denoise=False, view_match=False)
    variants = {v: _variant(v) for v in a.variant}
    with row_writer(a.out, a.overwrite) as write:
        for s in train_scenes(a.root, a.scenes):
            left, right, gt = s.load()
            md = 192 if s.kind == "kitti" else None
            for c in parse_corruptions(a.corrupt):
                lc, rc = c.apply(left, right, f"{s.kind}/{s.name}")
                lg, rg, _ = normalise_exposure(lc, rc)
                sig = max(noise_sigma(lg), noise_sigma(rg))
                row = {"name": s.name, "kind": s.kind, "cond": c.label, "sig": sig,
                       "sgbm": epe(sgbm.predict(lc, rc, max_disp=md), gt)}
                p = model.predict(lc, rc, max_disp=md)
                row["none"], row["none_var"] = epe(p, gt), float(np.nanmean(p.total))
                for name, (rf, d, sp) in variants.items():
                    ls, rs = (cv2.bilateralFilter(x, d, rf * sig, sp) for x in (lg, rg))
                    p = model.predict(ls, rs, max_disp=md)
                    row[name], row[name + "_var"] = epe(p, gt), float(np.nanmean(p.total))
                write(row)


def summarise(paths: list[str], thresholds: list[float]) -> str:
    rs = load_rows(paths)
    variants = sorted({k for r in rs for k in r if ":" in k and not k.endswith("_var")})
    cells = sorted({(r["kind"], r["cond"]) for r in rs})
    out = [f"{len(rs)} rows; cells: " + " ".join(f"{k[0]}/{c}" for k, c in cells),
           "none: rows > 1.1x SGBM " + str(sum(r["none"] > WORSE * r["sgbm"] for r in rs))]
    for v in variants:
        for t in thresholds:
            def pick(r: dict, v: str = v, t: float = t) -> float:
                return r[v] if r["sig"] >= t and v in r else r["none"]
            means = defaultdict(list)
            for r in rs:
                means[(r["kind"], r["cond"])].append((pick(r), r["none"]))
            bad = sum(pick(r) > WORSE * r["sgbm"] for r in rs)
            rel = np.mean([np.mean([x for x, _ in means[k]]) / np.mean([y for _, y in means[k]]) for k in cells])
            worse = sum(np.mean([x for x, _ in means[k]]) > np.mean([y for _, y in means[k]]) + 1e-9 for k in cells)
            cols = " ".join(f"{np.mean([x for x, _ in means[k]]):.2f}" for k in cells)
            out.append(f"variant {v} T {t:g}: rows > 1.1x SGBM {bad}, mean EPE / unsmoothed {rel:.3f}, cells worse "
                       f"than unsmoothed {worse}; {cols}")
    return "\n".join(out)


def main() -> None:
    ap = arguments(__doc__, "noise:3,dark:3,noise:4,dark:4,noise:5,dark:5", "8,10,12")
    ap.add_argument("--variant", action="append", default=None, help="R:D:S (range sigma x noise, diameter, space)")
    a = ap.parse_args()
    a.variant = a.variant or ["2:7:3", "3:7:3", "4:7:3", "6:7:3", "4:9:4.5"]
    dispatch(ap, a, summarise, sweep)


if __name__ == "__main__":
    run(main)
