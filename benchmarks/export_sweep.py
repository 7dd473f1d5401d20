"""Choose a hybrid-sgbm checkpoint's export settings on the SYNTHETIC validation sets only.

    python benchmarks/export_sweep.py RUN_DIR/last.pt [--json OUT.json]

1. Residual bounds: for each (trusted_residual, hole_residual) pair, EPE and bad-3 on a fixed synthetic
   validation set with the default renderer (set A: 12 pairs, 192x384, disparities to 128, seed 12345: the
   validation set of the first recipes' training config), on a second
   synthetic set (set B: 6 pairs, 256x512, seed 999) and on road-like scenes (set C: 8 pairs, 256x768, disparities
   to 192, every scene with a ground plane, windows on 30 % of the layers, seed 777), beside stock SGBM (the
   comparator) and the model's own prior. Score = mean over the sets of EPE / prior EPE + bad-3 / prior bad-3
   (the prior alone scores 2); the pair with the lowest score is chosen. The trusted bound is always finite
   (see BOUNDS). The same score, at each checkpoint's
   chosen bounds, decides between checkpoints, subject (since session 6) to the uncertainty guard of
   ``synthetic_uncertainty.py CURRENT CANDIDATE --guard``.
2. Calibration: with the chosen bounds, the scale of the predictive distribution is fitted on set A
   (stereo_unc.calibration.fit_scale); coverage at 68 / 95 % before and after, on every set.

Prints the `stereo-unc weights export` flags to use. Real images are never read (evaluation fixtures only).
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from stereo_unc import mogel
from stereo_unc.calibration import LEVELS, coverage_from_pit, fit_scale
from stereo_unc.cli.common import emit_json
from stereo_unc.inference.sgbm import sgbm
from stereo_unc.models import api
from stereo_unc.models.registry import create_model
from stereo_unc.training.checkpoint import load_safely
from stereo_unc.training.config import load_config
from stereo_unc.training.data import sgbm_range, validation_batches

# (trusted, hole) residual bounds in px; 0 = unbounded. The trusted bound is never free: a free trusted residual
# lets the network overrule verified SGBM matches, and the one time the score chose it (border run continued to
# step 3000, 1.8740 at free/free) the checkpoint did worse on real pairs than the one it displaced; rule changed
# (session 5) before any further real-pair evaluation, and disclosed as decided after seeing that evaluation.
BOUNDS = [(0.1, 0.1), (0.25, 0.25), (0.25, 1.0), (0.5, 0.5), (0.5, 2.0), (0.5, 0.0), (1.0, 4.0), (1.5, 0.0),
          (0.25, 0.0), (3.0, 0.0)]
PIXEL_STEP = 17  # every 17th finite validation pixel for the calibration fit (about 50 k targets)


def synthetic_sets(ck: dict) -> dict[str, list[dict[str, torch.Tensor]]]:
    """The three fixed synthetic validation sets A / B / C (module docstring), with the SGBM prior of the
    checkpoint's model config."""

    def val_set(*overrides: str) -> list[dict[str, torch.Tensor]]:
        cfg = load_config("hybrid-sgbm", list(overrides))
        cfg["model"] = {"name": ck["model_name"], "config": ck["model_config"]}  # the prior this model uses
        return validation_batches(cfg, True)

    # set A: the default renderer at the first recipes' training crop (the same pairs for every checkpoint)
    return {"A": val_set("data.height=192", "data.width=384", "data.max_disp=128", "data.val_size=12",
                         "data.val_seed=12345"),
            "B": val_set("data.val_size=6", "data.val_seed=999", "data.height=256", "data.width=512",
                         "data.max_disp=160"),
            "C": val_set("data.val_size=8", "data.val_seed=777", "data.height=256", "data.width=768",
                         "data.max_disp=192", "data.synth.p_ground=1.0", "data.synth.p_window=0.3")}


def model_at(ck: dict, trusted: float, hole: float) -> torch.nn.Module:
    """The checkpoint's model with residual bounds (trusted, hole) in px (0 = unbounded), in eval mode."""
    m = create_model(ck["model_name"], dict(ck["model_config"], trusted_residual=trusted, hole_residual=hole))
    m.load_state_dict(ck["state_dict"])
    return m.eval()


def _stock_sgbm(b: dict[str, torch.Tensor], nd: int) -> np.ndarray:
    lu = (b["left"][0].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    ru = (b["right"][0].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    return sgbm(lu, ru, nd).disparity


def _run(m: torch.nn.Module, vset: list[dict[str, torch.Tensor]]) -> list[dict[str, torch.Tensor]]:
    outs = []
    with torch.no_grad():
        for b in vset:
            outs.append(api.forward(m, b["left"], b["right"], prior_disp=b["prior_disp"],
                                    prior_valid=b["prior_valid"], max_disp=160))
    return outs


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("checkpoint")
    ap.add_argument("--json", default="")
    args = ap.parse_args()
    torch.set_num_threads(1)
    ck = load_safely(args.checkpoint)
    sets = synthetic_sets(ck)
    stock = {}
    for key, vset in sets.items():
        e_s, e_p = [], []
        for b in vset:
            g = b["disp"][0].numpy()
            ok = np.isfinite(g)
            nd = sgbm_range(float(g[ok].max()), 1.2)
            e_s.append(np.abs(_stock_sgbm(b, nd) - g)[ok])
            e_p.append(np.abs(b["prior_disp"][0, 0].numpy() - g)[ok])
        s, p = np.concatenate(e_s), np.concatenate(e_p)
        stock[key] = {"sgbm_epe": float(s.mean()), "sgbm_bad3": float((s > 3).mean() * 100),
                      "prior_epe": float(p.mean()), "prior_bad3": float((p > 3).mean() * 100)}
        print(f"set {key}: stock SGBM EPE {s.mean():.3f} bad3 {(s > 3).mean() * 100:.2f} | model prior EPE "
              f"{p.mean():.3f} bad3 {(p > 3).mean() * 100:.2f}", flush=True)
    rows = []
    for trusted, hole in BOUNDS:
        m = model_at(ck, trusted, hole)
        row = {"trusted_residual": trusted, "hole_residual": hole}
        for key, vset in sets.items():
            e = np.concatenate([np.abs(o["disp"][0].numpy() - b["disp"][0].numpy())[np.isfinite(b["disp"][0].numpy())]
                                for o, b in zip(_run(m, vset), vset, strict=True)])
            row[f"{key}_epe"], row[f"{key}_bad3"] = float(e.mean()), float((e > 3).mean() * 100)
        row["score"] = float(np.mean([row[f"{k}_epe"] / stock[k]["prior_epe"]
                                      + row[f"{k}_bad3"] / stock[k]["prior_bad3"] for k in sets]))
        rows.append(row)
        per_set = " | ".join(f"{k} EPE {row[f'{k}_epe']:.3f} bad3 {row[f'{k}_bad3']:.2f}" for k in sets)
        print(f"trusted {trusted or 'free'} hole {hole or 'free'}: {per_set} | score {row['score']:.4f}", flush=True)
    best = min(rows, key=lambda r: r["score"])
    m = model_at(ck, best["trusted_residual"], best["hole_residual"])
    K = api.mog_k(m)
    pit_sets = {}
    for key, vset in sets.items():
        ps, ys = [], []
        for o, b in zip(_run(m, vset), vset, strict=True):
            g = b["disp"][0].reshape(-1)
            idx = torch.nonzero(torch.isfinite(g)).reshape(-1)[::PIXEL_STEP]
            ps.append(o["mog_raw"][0].reshape(-1, o["mog_raw"].shape[-1])[idx])
            ys.append(g[idx])
        pit_sets[key] = (mogel.activate(torch.cat(ps), K), torch.cat(ys))
    cal = fit_scale(*pit_sets["A"])
    cov_other: dict[str, dict[float, dict[float, float]]] = {}
    for key in [k for k in sets if k != "A"]:
        p, y = pit_sets[key]
        cov_other[key] = {}
        for s in (1.0, cal.scale):
            u = mogel.mixture_cdf(mogel.rescale(p, s), y).double().numpy()
            cov_other[key][s] = {q: coverage_from_pit(u, q) for q in LEVELS}
    print(f"chosen (lowest score; prior alone = 2): trusted_residual {best['trusted_residual']} "
          f"hole_residual {best['hole_residual']}")
    print(f"calibration scale {cal.scale:.4f} fitted on set A ({cal.n} pixels): coverage 68/95 "
          f"{cal.before[0.68]:.3f}/{cal.before[0.95]:.3f} -> {cal.after[0.68]:.3f}/{cal.after[0.95]:.3f}; " + "; ".join(
              f"set {k} {c[1.0][0.68]:.3f}/{c[1.0][0.95]:.3f} -> {c[cal.scale][0.68]:.3f}/{c[cal.scale][0.95]:.3f}"
              for k, c in cov_other.items()))
    print(f"export flags: --set trusted_residual={best['trusted_residual']} --set hole_residual="
          f"{best['hole_residual']} --set calibration_scale={cal.scale:.4f}")
    if args.json:
        emit_json({"checkpoint_step": ck.get("step"), "baselines": stock, "bounds": rows, "chosen": best,
                   "calibration": cal.to_dict(),
                   "calibration_other_sets": {
                       k: {f"{s:g}": {f"{q:g}": v for q, v in c.items()} for s, c in cs.items()}
                       for k, cs in cov_other.items()}},
                  args.json, overwrite=True)


if __name__ == "__main__":
    main()
