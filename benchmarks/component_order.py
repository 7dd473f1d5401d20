"""The fixed sharp -> broad order of a MoG-EL record's mixture components, and what its classes mean on held-out scenes.

    python benchmarks/component_order.py --cache DIR [--weights default] [--per-scene 20000] [--json OUT] [--md OUT]

The record's cue head on the cue maps of its frozen source (stereo_unc.training.cue_fit cache of the clean
real-dev scenes, KITTI at max_disp 192, Middlebury with the automatic range; built under ``--cache`` when
missing), calibrated as the record says (stereo_unc.mogel.rescale with its scale, power and tail).

Fit (real-dev TRAINING scenes only): on ``--per-scene`` random pixels of each scene, every component's predictive
std ``sqrt(beta_k / (alpha_k - 1) (1 + 1 / nu_k))``, and its typical std: the median over those pixels weighted
by the pixel's responsibility ``p_k``. Components are ordered by it (label 0 = sharpest); each label's class is
``sharp`` (< 1 px), ``broad`` (1-4 px) or ``outlier`` (> 4 px). Prints the ``[components]`` table for the weights record
(stereo_unc.inference.components reads it).

Check (real-dev VALIDATION scenes, never used for the fit): per class of the winning label (argmax_k p_k
relabelled), the share of pixels, the median |error| and the median total std on GT pixels, and the fraction of
GT pixels with |error| > 3 px (the head's own blended disparity on the cached maps).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np
from results_io import add_output_args, check_outputs, write_outputs

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def weighted_median(v: np.ndarray, w: np.ndarray) -> float:
    """Median of ``v`` with weights ``w`` (the smallest value whose cumulative weight reaches half)."""
    i = np.argsort(v)
    c = np.cumsum(w[i])
    if c[-1] <= 0:
        return float("nan")
    return float(v[i][np.searchsorted(c, 0.5 * c[-1])])


def component_std(params: Any) -> np.ndarray:
    """Each component's predictive std (px), float64 ``[..., K]``."""
    a, b, nu = (getattr(params, f).double().numpy() for f in ("alpha", "beta", "nu"))
    return np.sqrt(b / (a - 1.0) * (1.0 + 1.0 / nu))


def main() -> None:
    import glob

    import torch

    from stereo_unc import mogel
    from stereo_unc.inference.components import CLASS_BOUNDS_PX, class_of
    from stereo_unc.training.cue_fit import build_cache, load_cached, predict_head
    from stereo_unc.weights import get_record, load_weights

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cache", required=True, help="cue_fit cache of the clean real-dev scenes (built when missing)")
    ap.add_argument("--weights", default="default")
    ap.add_argument("--root", default=str(SHARED / "real-dev"))
    ap.add_argument("--per-scene", type=int, default=20000)
    add_output_args(ap)
    a = ap.parse_args()
    check_outputs(a)
    torch.set_num_threads(1)
    build_cache(a.root, a.cache, threads=1, log=lambda m: print(m, flush=True))
    model = load_weights(a.weights).model
    cfg = model.cfg
    head, K, amin = model.cue.eval(), int(cfg.K), float(cfg.alpha_min)  # noqa: N806
    cal = (float(cfg.calibration_scale), float(getattr(cfg, "calibration_power", 0.0)),
           float(getattr(cfg, "calibration_tail", 1.0)))

    def params_of(s: Any) -> tuple[Any, np.ndarray]:
        p, disp = predict_head(head, s, K, amin)
        return mogel.rescale(p, *cal), disp

    train = [load_cached(p) for p in sorted(glob.glob(f"{a.cache}/train/*.npz")) if "@" not in Path(p).name]
    val = [load_cached(p) for p in sorted(glob.glob(f"{a.cache}/val/*.npz"))]
    stds, ps = [], []
    for i, s in enumerate(train):
        p, _ = params_of(s)
        h, w = s.gt.shape
        idx = np.random.default_rng(i).choice(h * w, min(a.per_scene, h * w), replace=False)
        stds.append(component_std(p).reshape(-1, K)[idx])
        ps.append(p.p.double().numpy().reshape(-1, K)[idx])
    std, pk = np.concatenate(stds), np.concatenate(ps)
    typical = np.array([weighted_median(std[:, k], pk[:, k]) for k in range(K)])
    usage = pk.mean(0)
    order = [int(k) for k in np.argsort(typical, kind="stable")]
    std_by_label = [round(float(typical[k]), 4) for k in order]
    classes = [class_of(v) for v in std_by_label]
    label_of = np.empty(K, np.int64)
    label_of[order] = np.arange(K)
    check: dict[str, dict[str, list[float]]] = {}
    for s in val:  # the check: never used for the order
        p, disp = params_of(s)
        cls = np.array(classes)[label_of[p.p[0].argmax(-1).numpy()]]
        ok = np.isfinite(s.gt)
        err = np.abs(disp - s.gt)
        tot = np.sqrt(mogel.total_variance(p)[0].double().numpy())
        for c in ("sharp", "broad", "outlier"):
            m = cls == c
            g = m & ok
            rec = check.setdefault(f"{s.kind}/{c}", {"share": [], "median_err": [], "bad3": [], "median_std": []})
            rec["share"].append(float(m.mean()))
            if g.sum() >= 50:
                rec["median_err"].append(float(np.median(err[g])))
                rec["bad3"].append(float((err[g] > 3).mean()))
                rec["median_std"].append(float(np.median(tot[g])))
    summary = {k: {q: (float(np.mean(v)) if v else None) for q, v in r.items()} | {"scenes_with_pixels": len(r["bad3"])}
               for k, r in check.items()}
    sha = get_record(a.weights).sha256 if not a.weights.endswith(".pt") else None
    out = {"weights": a.weights, "sha256": sha, "order": order, "std_px": std_by_label, "classes": classes,
           "bounds_px": list(CLASS_BOUNDS_PX), "usage_train_by_component": usage.tolist(), "per_scene": a.per_scene,
           "train_scenes": len(train), "val_scenes": len(val), "val_check": summary}
    toml = (f"[components]\n# sharp -> broad order of the mixture components (label = position in order), fitted by "
            f"benchmarks/component_order.py on the real-dev TRAINING scenes\norder = {order}\nstd_px = {std_by_label}\n"
            f"bounds_px = {list(CLASS_BOUNDS_PX)}\n")
    lines = [f"# Component order of `{a.weights}`", "", "```toml", toml.rstrip(), "```", "",
             "| label | component | typical std px (train) | class | train usage |", "|---|---|---|---|---|"]
    for lab, k in enumerate(order):
        lines.append(f"| {lab} | {k} | {std_by_label[lab]:.3f} | {classes[lab]} | {usage[k]:.4f} |")
    lines += ["", "Validation check (per class of the winning label; means over scenes; error stats over GT pixels "
              "of scenes with at least 50 such pixels):", "",
              "| data / class | pixel share | median abs error px | bad-3 | median total std px | scenes |",
              "|---|---|---|---|---|---|"]
    for k, r in sorted(summary.items()):
        f = {q: ("-" if r[q] is None else f"{r[q]:.3f}") for q in ("share", "median_err", "bad3", "median_std")}
        lines.append(f"| {k} | {f['share']} | {f['median_err']} | {f['bad3']} | {f['median_std']} | "
                     f"{r['scenes_with_pixels']} |")
    text = "\n".join(lines) + "\n"
    print(text)
    write_outputs(a, out, text)


if __name__ == "__main__":
    main()
