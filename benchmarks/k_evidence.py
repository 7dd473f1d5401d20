"""K = 1 against K = 20 cue heads on the real-dev validation split, where a mixture should help.

    python benchmarks/k_evidence.py --cache DIR --head NAME=PATH_OR_WEIGHTS [--head ...] [--json OUT] [--md OUT]

Every head reads the same cue maps of the frozen source model (stereo_unc.training.cue_fit.build_cache: the clean
real-dev scenes, train and validation, cached under ``--cache``; built when missing, one thread). A head is a
``cue_fit fit`` output (``.pt`` with ``state`` and ``cfg``) or weights whose model has a cue head (a record name
such as ``default``). Per head:

- its calibration scale (stereo_unc.training.cue_fit.calibrate, the same scale-only fit for every head) on the
  clean TRAINING scenes;
- on each validation scene, on its GT pixels: the predictive mixture NLL (stereo_unc.mogel.mixture_nll, nats per
  pixel) uncalibrated and calibrated, the 68 / 95 % coverage (PIT of stereo_unc.mogel.mixture_cdf), Spearman
  and AUSE-EPE of the total variance (stereo_unc.evaluation.uncertainty_metrics), EPE of the head's disparity;
  the NLL also at GT depth edges (benchmarks/uncertainty_split.py's ``edge`` mask: within 3 px of a GT step or a
  GT-derived occlusion) and on the textured interior; the components in use (pi_k > 1 %) and the mean
  responsibility entropy.

Means over scenes per kind. Only validation scenes are scored; the training scenes only give the scale.
"""

from __future__ import annotations

import argparse
import glob
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from results_io import add_output_args, check_outputs, write_outputs

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def load_head(spec: str) -> tuple[Any, int, float]:
    """(head, K, alpha_min) of a ``cue_fit fit`` output or of weights with a cue head."""
    from stereo_unc.models.cues import CueHead
    from stereo_unc.training.cue_fit import FitConfig

    if spec.endswith(".pt") and Path(spec).is_file():
        obj = torch.load(spec, map_location="cpu", weights_only=True)
        if "state" in obj and "cfg" in obj:
            cfg = FitConfig(**obj["cfg"])
            head = CueHead(int(obj["state"]["l1.0.weight"].shape[1]), cfg.K, cfg.width, blend=cfg.blend)
            head.load_state_dict(obj["state"])
            return head.eval(), cfg.K, cfg.alpha_min
    from stereo_unc.weights import load_weights

    model = load_weights(spec).model
    return model.cue.eval(), int(model.cfg.K), float(getattr(model.cfg, "alpha_min", 2.0))


def scene_metrics(params: Any, disp: np.ndarray, gt: np.ndarray, masks: dict[str, np.ndarray]) -> dict[str, Any]:
    from stereo_unc import mogel
    from stereo_unc.evaluation.uncertainty_metrics import summarise_uncertainty

    ok = np.isfinite(gt)
    y = torch.from_numpy(np.where(ok, gt, 0).astype(np.float32))[None]
    with torch.no_grad():
        nll = mogel.mixture_nll(params, y)[0].double().numpy()
        cdf = mogel.mixture_cdf(params, y)[0].double().numpy()
        m = mogel.moments(params)
    tot = m.total[0].double().numpy()
    err = np.abs(disp.astype(np.float64) - gt)
    u = summarise_uncertainty(err[ok], tot[ok])
    pit = np.abs(2 * cdf - 1)
    pi = params.p[0][torch.from_numpy(ok)].double().mean(0).numpy()
    ent = float(-(params.p[0] * params.log_p[0]).sum(-1)[torch.from_numpy(ok)].double().mean())
    rec: dict[str, Any] = {"nll": float(nll[ok].mean()), "cov68": float((pit[ok] <= 0.68).mean()),
                           "cov95": float((pit[ok] <= 0.95).mean()), "spearman": u["spearman"],
                           "ause_epe": u["ause_epe"], "epe": float(err[ok].mean()),
                           "components_used": int((pi > 0.01).sum()), "entropy": ent}
    for name, mk in masks.items():
        sel = mk & ok
        rec[f"nll_{name}"] = float(nll[sel].mean()) if sel.any() else None
        rec[f"pixels_{name}"] = int(sel.sum())
    return rec


def main() -> None:
    from uncertainty_split import gt_masks

    from stereo_unc import mogel
    from stereo_unc.training.cue_fit import build_cache, calibrate, load_cached, predict_head
    from stereo_unc.training.realdev import scenes as all_scenes

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cache", required=True)
    ap.add_argument("--head", action="append", required=True, help="NAME=PATH (cue_fit fit output or weights)")
    ap.add_argument("--root", default=str(SHARED / "real-dev"))
    add_output_args(ap)
    a = ap.parse_args()
    check_outputs(a)
    torch.set_num_threads(1)
    build_cache(a.root, a.cache, threads=1, log=lambda m: print(m, flush=True))
    train = [load_cached(p) for p in sorted(glob.glob(f"{a.cache}/train/*.npz")) if "@" not in Path(p).name]
    val = [load_cached(p) for p in sorted(glob.glob(f"{a.cache}/val/*.npz"))]
    lefts = {(s.kind, s.name): s for s in all_scenes(a.root)}
    masks = {}
    for s in val:
        left = lefts[(s.kind, s.name)].load()[0]
        m = gt_masks(left, s.gt)
        masks[(s.kind, s.name)] = {"edge": m["edge"], "interior": m["interior"]}
    rows: list[dict[str, Any]] = []
    cals: dict[str, Any] = {}
    for spec in a.head:
        name, _, path = spec.partition("=")
        head, K, amin = load_head(path)  # noqa: N806
        cal = calibrate(head, train, K, amin)
        cals[name] = {"K": K, "scale": cal.scale, "train_before": cal.before, "train_after": cal.after}
        print(name, json.dumps(cals[name]), flush=True)
        for s in val:
            p, disp = predict_head(head, s, K, amin)
            for cal_name, sc in (("raw", 1.0), ("calibrated", cal.scale)):
                rec = {"head": name, "K": K, "calibration": cal_name, "kind": s.kind, "name": s.name,
                       **scene_metrics(mogel.rescale(p, sc), disp, s.gt, masks[(s.kind, s.name)])}
                rows.append(rec)
                print(json.dumps(rec), flush=True)
    summary = summarise(rows)
    out = {"heads": a.head, "calibration": cals, "rows": rows, "summary": summary}
    text = markdown(out)
    print(text)
    write_outputs(a, out, text)


KEYS = ("nll", "nll_edge", "nll_interior", "cov68", "cov95", "spearman", "ause_epe", "epe", "components_used",
        "entropy")


def summarise(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["head"], r["calibration"], r["kind"]), []).append(r)
    out = []
    for (h, c, k), rs in groups.items():
        rec: dict[str, Any] = {"head": h, "K": rs[0]["K"], "calibration": c, "kind": k, "scenes": len(rs)}
        for key in KEYS:
            v = [r[key] for r in rs if r.get(key) is not None]
            rec[key] = float(np.mean(v)) if v else None
        out.append(rec)
    return out


def markdown(out: dict[str, Any]) -> str:
    lines = ["# K evidence: cue heads on the real-dev validation split (same cached cues)", "",
             "Made by `python benchmarks/k_evidence.py` (module docstring). NLL in nats per GT pixel, mean over "
             "scenes; edge = within 3 px of a GT step or GT-derived occlusion; interior = textured, far from edges.",
             "", "Heads: " + ", ".join(f"`{h}`" for h in out["heads"]) + ".",
             "", "| head | K | scale (fit on train) | train cov68 / cov95 after |", "|---|---|---|---|"]
    for n, c in out["calibration"].items():
        aft = c["train_after"]
        lines.append(f"| {n} | {c['K']} | {c['scale']:.4f} | {aft.get(0.68, aft.get('0.68', 0)):.3f} / "
                     f"{aft.get(0.95, aft.get('0.95', 0)):.3f} |")
    lines += ["", "| head | K | calibration | data | NLL | NLL edge | NLL interior | cov68 | cov95 | Spearman "
              "| AUSE-EPE "
              "| EPE | comps > 1 % | entropy |", "|" + "---|" * 14]
    for r in out["summary"]:
        f = {k: ("-" if r[k] is None else f"{r[k]:.3f}") for k in KEYS}
        lines.append(f"| {r['head']} | {r['K']} | {r['calibration']} | {r['kind']} | {f['nll']} | {f['nll_edge']} | "
                     f"{f['nll_interior']} | {f['cov68']} | {f['cov95']} | {f['spearman']} | {f['ause_epe']} | "
                     f"{f['epe']} | {f['components_used']} | {f['entropy']} |")
    lines += paired(out["rows"])
    return "\n".join(lines) + "\n"


def paired(rows: list[dict[str, Any]]) -> list[str]:
    """Per scene, calibrated, every K > 1 head minus the (first) K = 1 head: mean difference and the scenes where
    the mixture is better (lower NLL, higher Spearman)."""
    base = next((r["head"] for r in rows if r["K"] == 1), None)
    if base is None:
        return []
    by = {(r["head"], r["kind"], r["name"]): r for r in rows if r["calibration"] == "calibrated"}
    lines = ["", f"Paired per scene against `{base}` (calibrated; negative NLL difference = the mixture better):", "",
             "| head | data | metric | mean difference | scenes better | range |", "|---|---|---|---|---|---|"]
    for head in dict.fromkeys(r["head"] for r in rows if r["K"] > 1):
        for kind in sorted({r["kind"] for r in rows}):
            names = [n for (h, k, n) in by if h == base and k == kind]
            for q in ("nll", "nll_edge", "nll_interior", "spearman"):
                d = [by[(head, kind, n)][q] - by[(base, kind, n)][q] for n in names
                     if by[(head, kind, n)].get(q) is not None and by[(base, kind, n)].get(q) is not None]
                if d:
                    better = sum((x > 0) if q == "spearman" else (x < 0) for x in d)
                    lines.append(f"| {head} | {kind} | {q} | {np.mean(d):+.4f} | {better} of {len(d)} | "
                                 f"{min(d):+.3f} .. {max(d):+.3f} |")
    return lines


if __name__ == "__main__":
    main()
