"""How strong, and from which noise level, the smoothing of very noisy pairs should be (stereo_unc.inference.denoise),
chosen on the real-dev TRAIN scenes under the seeded corruption suite.

    python benchmarks/denoise_sweep.py [--corrupt noise:3,dark:3,noise:4,dark:4,noise:5,dark:5] \
        [--variant 2:7:3 --variant 3:7:3 ...] [--scenes N] --out ROWS.jsonl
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
import json
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
WORSE = 1.10


def _variant(spec: str) -> tuple[float, int, float]:
    r, d, s = spec.split(":")
    return float(r), int(d), float(s)


def sweep(a: argparse.Namespace) -> None:
    from stereo_unc.evaluation.corrupt import parse_corruptions
    from stereo_unc.evaluation.evaluate import metric_disparity
    from stereo_unc.evaluation.metrics import kitti_fill
    from stereo_unc.inference.denoise import noise_sigma
    from stereo_unc.inference.exposure import normalise_exposure
    from stereo_unc.inference.predictor import Predictor
    from stereo_unc.training.realdev import split

    scenes = split(a.root)["train"]
    if a.scenes:
        scenes = scenes[:: max(1, len(scenes) // a.scenes)][: a.scenes]
    sgbm, model = Predictor("sgbm", threads=a.threads), Predictor("default", threads=a.threads, denoise=False)
    variants = {v: _variant(v) for v in a.variant}
    with open(a.out, "a") as f:
        for s in scenes:
            left, right, gt = s.load()
            ok = np.isfinite(gt)
            md = 192 if s.kind == "kitti" else None

            def epe(pred: object, gt: np.ndarray = gt, ok: np.ndarray = ok) -> float:
                return float(np.abs(kitti_fill(metric_disparity(pred)) - gt)[ok].mean())

            for c in parse_corruptions(a.corrupt):
                lc, rc = c.apply(left, right, f"{s.kind}/{s.name}")
                lg, rg, _ = normalise_exposure(lc, rc)
                sig = max(noise_sigma(lg), noise_sigma(rg))
                row = {"name": s.name, "kind": s.kind, "cond": c.label, "sig": sig,
                       "sgbm": epe(sgbm.predict(lc, rc, max_disp=md))}
                p = model.predict(lc, rc, max_disp=md)
                row["none"], row["none_var"] = epe(p), float(np.nanmean(p.total))
                for name, (rf, d, sp) in variants.items():
                    ls, rs = (cv2.bilateralFilter(x, d, rf * sig, sp) for x in (lg, rg))
                    p = model.predict(ls, rs, max_disp=md)
                    row[name], row[name + "_var"] = epe(p), float(np.nanmean(p.total))
                f.write(json.dumps(row) + "\n")
                f.flush()
                print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in row.items()}), flush=True)


def summarise(paths: list[str], thresholds: list[float]) -> str:
    rows: dict[tuple[str, str], dict] = {}
    for p in paths:
        for line in open(p):
            r = json.loads(line)
            rows.setdefault((r["name"], r["cond"]), {}).update(r)
    rs = list(rows.values())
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
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--root", default=str(ROOT.parent / "shared" / "data" / "real-dev"))
    ap.add_argument("--corrupt", default="noise:3,dark:3,noise:4,dark:4,noise:5,dark:5")
    ap.add_argument("--variant", action="append", default=None, help="R:D:S (range sigma x noise, diameter, space)")
    ap.add_argument("--scenes", type=int, default=None, help="only N train scenes, evenly spaced")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=None)
    ap.add_argument("--summarise", nargs="+", default=None)
    ap.add_argument("--thresholds", default="8,10,12")
    a = ap.parse_args()
    if a.summarise:
        print(summarise(a.summarise, [float(x) for x in a.thresholds.split(",")]))
        return
    if not a.out:
        ap.error("--out is needed to sweep")
    a.variant = a.variant or ["2:7:3", "3:7:3", "4:7:3", "6:7:3", "4:9:4.5"]
    sweep(a)


if __name__ == "__main__":
    main()
