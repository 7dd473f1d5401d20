"""Would a per-image fallback to SGBM remove the corrupted worst cases? Data and analysis, on real-dev TRAIN scenes.

Per train scene and corruption (clean, dark:1/3/4/5, noise:3/5; seeded as realdev_eval.py seeds them): EPE of the
default, of the blend's SGBM end (w = 0: SGBM's kept matches on the exposure-gained pair, devkit-filled) and of the
comparator (``--weights sgbm``), with image-level signals a gate could read before choosing:

- ``res_med``: median |left(x) - right(x - d0(x))| in grey levels over SGBM's kept matches (after the exposure gain):
  at a correct match this is mostly sensor noise, so it measures noise without being fooled by texture;
- ``gain`` (the exposure gain), ``valid`` (SGBM's kept fraction), ``dev`` (mean |answer - SGBM's end| on kept
  matches), ``logvar`` (mean log total variance of the default).

    python benchmarks/fallback_gate.py collect --shard 0/2 --out A.jsonl     # and --shard 1/2 --out B.jsonl
    python benchmarks/fallback_gate.py analyse A.jsonl B.jsonl

``analyse`` prints the rows more than 10 % worse than SGBM, each signal's Spearman correlation with log(EPE / SGBM),
and for thresholds on ``res_med`` and ``gain`` what a gate that falls back to the comparator exactly (ratio 1) would
give: how often it fires (and on clean pairs), the worst ratio left and the mean ratio per corruption.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CORRUPTIONS = "dark:1,dark:3,dark:4,dark:5,noise:3,noise:5"


def collect(root: str, shard: str, out: str, overwrite: bool = False) -> None:
    import cv2
    import torch

    from stereo_unc.evaluation.corrupt import parse_corruptions
    from stereo_unc.inference.exposure import normalise_exposure
    from stereo_unc.inference.predictor import Predictor
    from stereo_unc.models.hybrid import kept_prior_fill
    from stereo_unc.training.realdev import split

    torch.set_num_threads(1)
    i, n = (int(x) for x in shard.split("/"))
    target = Path(out)
    if target.exists() and not overwrite:
        raise SystemExit(f"{out} exists: pass --overwrite to replace it")
    part = target.with_name(f".{target.name}.part")  # renamed into place once every row is written
    model, comparator = Predictor("default", threads=1), Predictor("sgbm", threads=1)
    with open(part, "w") as f:
        for s in split(root)["train"][i::n]:
            left, right, gt = s.load()
            md = 192 if s.kind == "kitti" else None
            ok = np.isfinite(gt) & (gt > 0)

            def epe(d: np.ndarray) -> float:
                return float(np.abs(d[ok] - gt[ok]).mean())  # noqa: B023 - used within the loop

            for c in [None, *parse_corruptions(CORRUPTIONS)]:
                lc, rc = (left, right) if c is None else c.apply(left, right, f"{s.kind}/{s.name}")
                pred = model.predict(lc, rc, max_disp=md)
                m = int(round(pred.meta["max_disp"]))
                lg, rg, g = normalise_exposure(lc, rc)
                d0, v, _ = model.prior_for(lg, rg, m)
                end = kept_prior_fill(d0, v)[0, 0].numpy()
                kept = v[0, 0].numpy() > 0.5
                d = d0[0, 0].numpy()
                gl = cv2.cvtColor(lg, cv2.COLOR_RGB2GRAY).astype(np.float32)
                gr = cv2.cvtColor(rg, cv2.COLOR_RGB2GRAY).astype(np.float32)
                h, w = gl.shape
                xs = np.arange(w, dtype=np.float32)[None].repeat(h, 0) - d
                ys = np.arange(h, dtype=np.float32)[:, None].repeat(w, 1)
                res = np.abs(gl - cv2.remap(gr, xs, ys, cv2.INTER_LINEAR))[kept & (xs >= 0)]
                rec = {"scene": s.name, "kind": s.kind, "corrupt": "clean" if c is None else c.label, "gain": g.gain,
                       "epe": epe(pred.disparity), "alt": epe(end),
                       "sgbm": epe(comparator.predict(lc, rc, max_disp=md).disparity), "valid": float(kept.mean()),
                       "res_med": float(np.median(res)), "dev": float(np.abs(pred.disparity - end)[kept].mean()),
                       "logvar": float(np.log(pred.aleatoric + pred.epistemic).mean())}
                f.write(json.dumps(rec) + "\n")
                f.flush()
    part.replace(target)


def analyse(files: list[str]) -> None:
    from scipy.stats import spearmanr

    rows = [json.loads(line) for p in files for line in open(p) if line.startswith("{")]
    for r in rows:
        r["ratio"] = r["epe"] / r["sgbm"]
    bad = sorted((r for r in rows if r["ratio"] > 1.1), key=lambda r: -r["ratio"])
    print(f"{len(rows)} rows; {len(bad)} more than 10 % worse than SGBM")
    for r in bad:
        print(f"  {r['scene']:10s} {r['corrupt']:8s} {r['ratio']:.2f}x (SGBM end {r['alt'] / r['sgbm']:.2f}x) "
              f"gain {r['gain']:.2f} res_med {r['res_med']:.2f} valid {r['valid']:.2f}")
    y = np.log([r["ratio"] for r in rows])
    for key in ("res_med", "gain", "valid", "dev", "logvar"):
        print(f"Spearman({key}, log ratio) = {spearmanr([r[key] for r in rows], y).correlation:.3f}")
    corr = sorted({r["corrupt"] for r in rows})
    print("no gate: mean ratio " + ", ".join(f"{k} {np.mean([r['ratio'] for r in rows if r['corrupt'] == k]):.3f}"
                                             for k in corr))
    for key, taus in (("res_med", (4, 5, 6, 8, 10, 12, 14)), ("gain", (1.25, 2.0, 2.5, 3.0))):
        for tau in taus:
            out = [1.0 if r[key] > tau else r["ratio"] for r in rows]
            fired = [r for r in rows if r[key] > tau]
            per = ", ".join(f"{k} {np.mean([o for r, o in zip(rows, out, strict=True) if r['corrupt'] == k]):.3f}"
                            for k in corr)
            print(f"gate {key} > {tau}: fires {len(fired)} ({sum(r['corrupt'] == 'clean' for r in fired)} clean), "
                  f"worst {max(out):.2f}, {sum(o > 1.1 for o in out)} > 1.1x; mean ratio {per}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("collect")
    c.add_argument("--root", default=str(ROOT.parent / "shared" / "data" / "real-dev"))
    c.add_argument("--shard", default="0/1")
    c.add_argument("--out", required=True)
    c.add_argument("--overwrite", action="store_true")
    a_ = sub.add_parser("analyse")
    a_.add_argument("files", nargs="+")
    a = ap.parse_args()
    if a.cmd == "collect":
        collect(a.root, a.shard, a.out, a.overwrite)
    else:
        analyse(a.files)


if __name__ == "__main__":
    main()
