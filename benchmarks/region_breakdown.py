"""Where does a hybrid-sgbm checkpoint gain or lose against its prior? SYNTHETIC validation sets only.

    python benchmarks/region_breakdown.py CHECKPOINT [--trusted 1.5] [--hole 0] [--json OUT.json]

On export_sweep's sets A / B / C, EPE, bad-3 and D1 (> 3 px and > 5 %, KITTI's outlier rule) of stock SGBM
(KITTI-devkit fill), the model's prior d0 and the model's gamma, split by region:

- ``trusted``: the prior passed SGBM's checks (``prior_valid``);
- ``band``: the leftmost numDisparities columns (matches there reach past the right view's border);
- ``band_out``: pixels whose match lies left of the right view (x - d < 0: no match exists, in or out of the band);
- ``holes``: every other pixel where the prior is not valid (occlusions, textureless, failed checks);
- ``all``.

Also the occluded / visible split of the GT occlusion mask. Real images are never read.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from export_sweep import _run, _stock_sgbm, model_at, synthetic_sets

from stereo_unc.cli.common import emit_json
from stereo_unc.evaluation.metrics import KITTI_ABS_THRESH, KITTI_REL_THRESH
from stereo_unc.training.checkpoint import load_safely
from stereo_unc.training.data import sgbm_range

REGIONS = ("trusted", "band", "band_out", "holes", "occluded", "visible", "all")


def _scores(err: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    if err.size == 0:
        return {"n": 0, "epe": float("nan"), "bad3": float("nan"), "d1": float("nan")}
    return {"n": int(err.size), "epe": float(err.mean()), "bad3": float((err > 3).mean() * 100),
            "d1": float(((err > KITTI_ABS_THRESH) & (err > KITTI_REL_THRESH * gt)).mean() * 100)}


def breakdown(ck: dict, trusted: float, hole: float) -> dict[str, dict[str, dict[str, dict[str, float]]]]:
    """``{set: {method: {region: {n, epe, bad3, d1}}}}`` for methods stock / prior / model."""
    m = model_at(ck, trusted, hole)
    result = {}
    for key, vset in synthetic_sets(ck).items():
        acc: dict[str, dict[str, list[tuple[np.ndarray, np.ndarray]]]] = {
            meth: {r: [] for r in REGIONS} for meth in ("stock", "prior", "model")}
        for o, b in zip(_run(m, vset), vset, strict=True):
            g = b["disp"][0].numpy()
            ok = np.isfinite(g)
            nd = sgbm_range(float(g[ok].max()), 1.2)
            valid = b["prior_valid"][0, 0].numpy() > 0.5
            band = np.zeros_like(ok)
            band[:, :nd] = True
            occ = b["occ"][0].numpy() if "occ" in b else np.zeros_like(ok)
            out_of_view = np.arange(g.shape[1])[None, :] - np.where(ok, g, 0.0) < 0
            masks = {"trusted": ok & valid, "band": ok & ~valid & band, "band_out": ok & out_of_view,
                     "holes": ok & ~valid & ~band,
                     "occluded": ok & occ, "visible": ok & ~occ, "all": ok}
            preds = {"stock": _stock_sgbm(b, nd), "prior": b["prior_disp"][0, 0].numpy(),
                     "model": o["disp"][0].numpy()}
            for meth, p in preds.items():
                e = np.abs(p - g)
                for r, mk in masks.items():
                    acc[meth][r].append((e[mk], g[mk]))
        result[key] = {meth: {r: _scores(np.concatenate([e for e, _ in v]), np.concatenate([t for _, t in v]))
                              for r, v in regs.items()} for meth, regs in acc.items()}
    return result


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("checkpoint")
    ap.add_argument("--trusted", type=float, default=1.5)
    ap.add_argument("--hole", type=float, default=0.0)
    ap.add_argument("--json", default="")
    args = ap.parse_args()
    torch.set_num_threads(1)
    res = breakdown(load_safely(args.checkpoint), args.trusted, args.hole)
    for key, meths in res.items():
        print(f"set {key}")
        for r in REGIONS:
            cells = " | ".join(f"{meth} {v[r]['epe']:6.3f} {v[r]['bad3']:5.2f} {v[r]['d1']:5.2f}"
                               for meth, v in meths.items())
            print(f"  {r:9s} ({meths['model'][r]['n'] / max(1, meths['model']['all']['n']) * 100:5.1f} %): {cells}")
    if args.json:
        emit_json({"trusted_residual": args.trusted, "hole_residual": args.hole, "sets": res}, args.json,
                  overwrite=True)


if __name__ == "__main__":
    main()
