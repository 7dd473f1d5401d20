"""How well a hybrid-sgbm checkpoint's uncertainty ranks its errors on the SYNTHETIC sets A / B / C of
export_sweep (never real images).

    python benchmarks/synthetic_uncertainty.py CKPT [CKPT ...] [--trusted 1.5] [--hole 0] [--json OUT.json]
    python benchmarks/synthetic_uncertainty.py CKPT_A CKPT_B --cross
    python benchmarks/synthetic_uncertainty.py CURRENT CANDIDATE --guard

--guard is the uncertainty half of the rule that decides between checkpoints (committed in session 6, before
stage 5 of the seventh recipe was scored; stage 4 had been shipped on export_sweep's disparity score alone and
ranked worse on Motorcycle than stage 3): a candidate that export_sweep scores lower replaces the current model
only if, on every synthetic set, its tv Spearman(total) is at least the current one's minus GUARD_SPEARMAN and
its AUSE-EPE(total) at most the current one's times GUARD_AUSE.

Per set: Spearman rank correlation of total and of aleatoric variance with |error|, AUSE-EPE of the total
variance (stereo_unc.evaluation.uncertainty_metrics), at the given residual bounds, and the size of the variance
against the errors (mean |error|^2 / mean total variance, and the median of |error|^2 / variance: about 1 and
below 1 for a variance of the right size; uncalibrated: divide by calibration_scale^2 for the exported
model); and the same Spearman on the pixels whose prior is trusted and visible ("tv": SGBM valid, not
occluded). Over all pixels the ranking is
dominated by separating gross errors (holes, the image border) from the rest; the tv subset is the regime of
real pairs with dense, mostly small errors (KITTI: EPE about 1 px), where ranking fine errors is what counts.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from export_sweep import _run, model_at, synthetic_sets

from stereo_unc import mogel
from stereo_unc.cli.common import emit_json
from stereo_unc.evaluation.uncertainty_metrics import ause, err2_over_var, sparsification, spearman
from stereo_unc.models import api
from stereo_unc.training.checkpoint import load_safely


def pixel_arrays(m: torch.nn.Module, vset: list[dict]) -> dict[str, np.ndarray]:
    """Per pixel with finite GT over one synthetic set: |error|, total and aleatoric variance, the
    responsibility-weighted alpha - 1 and nu, and the tv mask (prior trusted and pixel visible), each concatenated over
    the set's pairs."""
    K = api.mog_k(m)
    parts: dict[str, list[np.ndarray]] = {"err": [], "total": [], "aleatoric": [], "alpha_m1": [], "nu": [], "tv": []}
    for o, b in zip(_run(m, vset), vset, strict=True):
        g = b["disp"][0].numpy()
        ok = np.isfinite(g)
        params = mogel.activate(o["mog_raw"], K)
        mo = mogel.moments(params)
        trusted = b["prior_valid"].reshape(g.shape).numpy() > 0.5
        visible = ~b["occ"][0].numpy() if "occ" in b else np.ones_like(ok)
        parts["err"].append(np.abs(o["disp"][0].numpy() - g)[ok])
        parts["total"].append(mo.total[0].numpy()[ok])
        parts["aleatoric"].append(mo.aleatoric[0].numpy()[ok])
        parts["alpha_m1"].append((params.p * (params.alpha - 1.0)).sum(-1)[0].numpy()[ok])
        parts["nu"].append((params.p * params.nu).sum(-1)[0].numpy()[ok])
        parts["tv"].append((trusted & visible)[ok])
    return {k: np.concatenate(v) for k, v in parts.items()}


def rank_metrics(path: str, trusted: float, hole: float, sets: dict | None = None) -> tuple[dict, dict]:
    """Metrics of one checkpoint per synthetic set, and the sets (built on first use, reusable)."""
    ck = load_safely(path)
    sets = sets or synthetic_sets(ck)
    m = model_at(ck, trusted, hole)
    res = {}
    for key, vset in sets.items():
        px = pixel_arrays(m, vset)
        e, u, a, t = px["err"], px["total"], px["aleatoric"], px["tv"]
        res[key] = {"spearman_total": spearman(u, e), "spearman_aleatoric": spearman(a, e),
                    "ause_epe_total": ause(sparsification(e, u, 20, "epe")),
                    "tv_fraction": float(t.mean()), "tv_epe": float(e[t].mean()),
                    "tv_spearman_total": spearman(u[t], e[t]), "tv_spearman_aleatoric": spearman(a[t], e[t]),
                    "err2_over_var": err2_over_var(e, u),
                    "median_err2_over_var": float(np.median(e.astype(np.float64) ** 2 / u)),
                    "alpha_m1_p50": float(np.median(px["alpha_m1"])),
                    "alpha_m1_p99": float(np.percentile(px["alpha_m1"], 99)),
                    "spearman_nu": spearman(px["nu"], e)}
    return res, sets


GUARD_SPEARMAN = 0.01
GUARD_AUSE = 1.02


def uncertainty_guard(current: dict, candidate: dict) -> list[str]:
    """Reasons the candidate fails the guard (empty: it passes); arguments are :func:`rank_metrics` results."""
    fails = []
    for key, cur in current.items():
        cand = candidate[key]
        if cand["tv_spearman_total"] < cur["tv_spearman_total"] - GUARD_SPEARMAN:
            fails.append(f"set {key}: tv Spearman {cand['tv_spearman_total']:.3f} < "
                         f"{cur['tv_spearman_total']:.3f} - {GUARD_SPEARMAN}")
        if cand["ause_epe_total"] > cur["ause_epe_total"] * GUARD_AUSE:
            fails.append(f"set {key}: AUSE-EPE {cand['ause_epe_total']:.3f} > "
                         f"{cur['ause_epe_total']:.3f} x {GUARD_AUSE}")
    return fails


def cross_ranking(paths: list[str], trusted: float, hole: float) -> dict[str, dict[str, float]]:
    """Per set, Spearman on tv pixels of checkpoint a's total variance against checkpoint b's |error|, for every
    ordered pair (a, b): separates "its uncertainty ranks worse" (row a low for every b) from "its errors are
    harder to rank" (column b low for every a). Pixels where any model's pair lacks GT are the same for all."""
    cks = [load_safely(p) for p in paths]
    sets = synthetic_sets(cks[0])
    models = [model_at(c, trusted, hole) for c in cks]
    out: dict[str, dict[str, float]] = {}
    for key, vset in sets.items():
        px = [pixel_arrays(m, vset) for m in models]
        t = px[0]["tv"]
        out[key] = {f"u{i}-e{j}": spearman(px[i]["total"][t], px[j]["err"][t])
                    for i in range(len(px)) for j in range(len(px))}
        out[key].update({f"tv_bad1_{j}": float(100 * (px[j]["err"][t] > 1).mean()) for j in range(len(px))})
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("checkpoints", nargs="+")
    ap.add_argument("--trusted", type=float, default=1.5)
    ap.add_argument("--hole", type=float, default=0.0)
    ap.add_argument("--json", default="")
    ap.add_argument("--cross", action="store_true", help="tv Spearman of each checkpoint's uncertainty against "
                    "each checkpoint's errors (cross_ranking) instead of the per-checkpoint metrics")
    ap.add_argument("--guard", action="store_true", help="with CURRENT CANDIDATE: apply the uncertainty guard "
                    "(module docstring) and exit 1 if the candidate fails it")
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.guard and len(args.checkpoints) != 2:
        ap.error("--guard takes exactly two checkpoints: CURRENT CANDIDATE")
    if args.cross:
        cross = cross_ranking(args.checkpoints, args.trusted, args.hole)
        for i, p in enumerate(args.checkpoints):
            print(f"{i}: {p}")
        for key, r in cross.items():
            print(key + ": " + " ".join(f"{k} {v:.3f}" for k, v in r.items()), flush=True)
        if args.json:
            emit_json(cross, args.json, overwrite=True)
        return
    sets, out = None, {}
    for path in args.checkpoints:
        res, sets = rank_metrics(path, args.trusted, args.hole, sets)
        out[path] = res
        print(path + ": " + " | ".join(
            f"{k} Spearman total {r['spearman_total']:.3f} aleatoric {r['spearman_aleatoric']:.3f} "
            f"AUSE-EPE {r['ause_epe_total']:.3f} tv Spearman total {r['tv_spearman_total']:.3f} "
            f"aleatoric {r['tv_spearman_aleatoric']:.3f} mean err^2 / mean var {r['err2_over_var']:.3g} "
            f"median err^2 / var {r['median_err2_over_var']:.3g} alpha-1 p50 {r['alpha_m1_p50']:.3g} "
            f"p99 {r['alpha_m1_p99']:.3g} Spearman nu {r['spearman_nu']:.3f}" for k, r in res.items()), flush=True)
    if args.json:
        emit_json(out, args.json, overwrite=True)
    if args.guard:
        fails = uncertainty_guard(out[args.checkpoints[0]], out[args.checkpoints[1]])
        print("guard: " + ("PASS" if not fails else "FAIL: " + "; ".join(fails)))
        raise SystemExit(1 if fails else 0)


if __name__ == "__main__":
    main()
