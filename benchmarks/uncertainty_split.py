"""Does the default's aleatoric / epistemic split mean what it says? Controlled experiments, and interval coverage.

    python benchmarks/uncertainty_split.py [--parts noise,shift,borders,coverage] [--sigmas 0,2,4,8]
        [--seeds 0,1,2,3] [--per-kind N] [--weights default] [--json OUT.json] [--md OUT.md]

On the shipped default (torch runtime, ``Predictor.predict`` as ``predict`` runs it; KITTI at max_disp 192 as
benchmarks/realdev_eval.py scores it, Middlebury and rescaled copies with the automatic range; one thread):

1. ``noise``: Gaussian noise of known sigma (grey levels, seeded by scene, view and sigma) added to both views
   of synthetic pairs (stereo_unc.data.synthetic.render_pair, ``--seeds``) and of the real-dev validation
   scenes. Per image: the median aleatoric and epistemic variance and the median per-pixel aleatoric share
   a / (a + e); per kind the mean over images and whether each step of sigma raises it (monotone).
2. ``shift``: the validation scenes clean against benchmarks/unseen_conditions.py's cases (scale:0.5,
   scale:0.75 by stereo_unc.training.realdev.rescale, grey): the median per-pixel epistemic share e / (a + e);
   with ``--oakd DIR`` also the 12 OAK-D pairs of the ``stereodemo`` package (a camera the model never saw; no
   GT; ``NAME_left.png`` / ``NAME_right.png`` as benchmarks/adapt_realdev.py reads them), against the clean
   validation scenes of every kind.
3. ``borders``: masks from the GT (left view only): *occluded* (a pixel whose ray into the right view is hidden
   by a nearer GT surface, on the GT with its holes filled by the background of their row), *near an edge*
   (within 3 px of a step above 2 px between measured GT pixels of a 3x3 window, or occluded) and *textured
   interior* (local grey std in the top 40 % of the image, GT known, more than 7 px from any edge or occlusion);
   the median aleatoric share in each. On synthetic pairs the renderer's exact occlusion mask and disparity are used.
4. ``coverage``: the fraction of GT pixels with |disparity - GT| <= q for the 68 / 95 % half-widths the
   product computes (``predict(..., intervals=(0.68, 0.95))``), per kind, clean and under each shift case.

Validation scenes only (docs/realdev_split.md); nothing here is fitted.
"""

from __future__ import annotations

import argparse
import json
import time
import zlib
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from results_io import add_output_args, check_outputs, write_outputs

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
SHIFTS = ("scale:0.5", "scale:0.75", "grey")
LEVELS = (0.68, 0.95)


def add_noise(img: np.ndarray, sigma: float, tag: str) -> np.ndarray:
    """``img`` (uint8) plus Gaussian noise of std ``sigma`` grey levels, rounded and clipped; seeded by ``tag``."""
    if sigma <= 0:
        return img
    rng = np.random.default_rng(zlib.crc32(f"{tag}/{sigma}".encode()))
    return np.clip(np.rint(img.astype(np.float64) + rng.normal(0.0, sigma, img.shape)), 0, 255).astype(np.uint8)


def grey(img: np.ndarray) -> np.ndarray:
    """As benchmarks/unseen_conditions.py makes its ``grey`` case: luma repeated in three channels."""
    return np.repeat(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)[..., None], 3, axis=2)


def shares(ale: np.ndarray, epi: np.ndarray, mask: np.ndarray | None = None) -> dict[str, float]:
    """Medians of the aleatoric, epistemic variance and of the per-pixel aleatoric share over ``mask``."""
    a, e = ale.astype(np.float64), epi.astype(np.float64)
    ok = np.isfinite(a) & np.isfinite(e) & ((a + e) > 0)
    if mask is not None:
        ok &= mask
    if not ok.any():
        return {"pixels": 0}
    a, e = a[ok], e[ok]
    return {"pixels": int(ok.sum()), "median_aleatoric": float(np.median(a)), "median_epistemic": float(np.median(e)),
            "aleatoric_share": float(np.median(a / (a + e)))}


def fill_background(gt: np.ndarray) -> np.ndarray:
    """Holes (non-finite) of each row set to the smaller of the nearest known values left and right (the
    background), ends extended; rows without any known value stay NaN."""
    d = np.where(np.isfinite(gt), gt, np.nan).astype(np.float64)
    h, w = d.shape
    idx = np.where(np.isfinite(d), np.arange(w)[None, :], -1)
    left_i = np.maximum.accumulate(idx, axis=1)
    idx_r = np.where(np.isfinite(d), np.arange(w)[None, :], w)
    right_i = np.minimum.accumulate(idx_r[:, ::-1], axis=1)[:, ::-1]
    rows = np.arange(h)[:, None]
    lv = np.where(left_i >= 0, d[rows, np.clip(left_i, 0, w - 1)], np.nan)
    rv = np.where(right_i < w, d[rows, np.clip(right_i, 0, w - 1)], np.nan)
    fill = np.fmin(lv, rv)
    return np.where(np.isfinite(d), d, fill)


def occluded_from_gt(d: np.ndarray, tol: float = 1.0) -> np.ndarray:
    """Left pixels hidden in the right view: some pixel ``s`` columns to the right has a disparity of at least
    ``d + s + tol`` (it lands left of this pixel's match, nearer the camera). ``d``: dense, NaN = unknown."""
    h, w = d.shape
    z = np.where(np.isfinite(d), d, -np.inf)
    best = np.full((h, w), -np.inf)
    top = int(np.nanmax(d)) + 2 if np.isfinite(d).any() else 0
    for s in range(1, min(top, w)):
        np.maximum(best[:, : w - s], z[:, s:] - s, out=best[:, : w - s])
    return np.isfinite(d) & (best >= d + tol)


def _dilate(m: np.ndarray, r: int) -> np.ndarray:
    return cv2.dilate(m.astype(np.uint8), np.ones((2 * r + 1, 2 * r + 1), np.uint8)) > 0


def gt_masks(left: np.ndarray, gt: np.ndarray, occ: np.ndarray | None = None,
             step: float = 2.0) -> dict[str, np.ndarray]:
    """The ``borders`` masks (module docstring) of one scene; ``occ``: an exact occlusion mask when known."""
    known = np.isfinite(gt)
    d = fill_background(gt)
    near = _dilate(known, 3)  # where the filled GT stands on measured GT (KITTI's LiDAR is sparse)
    if occ is None:
        occ = occluded_from_gt(d) & near
    k = np.ones((3, 3), np.uint8)  # steps between measured GT pixels only (not across filled holes)
    hi_k = cv2.dilate(np.where(known, gt, -1e6).astype(np.float32), k)
    lo_k = cv2.erode(np.where(known, gt, 1e6).astype(np.float32), k)
    jump = known & (hi_k - lo_k > step)
    edge = _dilate(jump, 3) | occ
    g = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY).astype(np.float32)
    mean = cv2.blur(g, (7, 7))
    tex = np.sqrt(np.maximum(cv2.blur(g * g, (7, 7)) - mean * mean, 0))
    hi = tex >= np.percentile(tex[near], 60)
    interior = hi & known & ~_dilate(edge, 7)
    return {"occluded": occ, "edge": edge, "interior": interior}


def coverage(pred: Any, gt: np.ndarray) -> dict[str, float]:
    """Coverage of the product's half-widths on GT pixels, their median, Spearman(total, |err|)."""
    from scipy.stats import spearmanr

    from stereo_unc.evaluation.evaluate import metric_disparity

    d = metric_disparity(pred)
    ok = np.isfinite(gt) & np.isfinite(d)
    err = np.abs(d - gt)[ok]
    out: dict[str, float] = {"epe": float(err.mean()),
                             "spearman": float(spearmanr(pred.total[ok], err).statistic)}
    for lv in LEVELS:
        key = f"{round(lv * 100)}"
        q = pred.intervals[key][ok]
        out[f"cov{key}"] = float((err <= q).mean())
        out[f"median_q{key}"] = float(np.median(q))
    return out


def save_samples(path: Path, pred: Any, left: np.ndarray, gt: np.ndarray, n: int = 3000) -> None:
    """``n`` random GT pixels of a prediction with intervals: |error|, the product's half-widths, the total
    variance and cues a new scene also has (local texture, disparity, image size, colour, noise estimate)."""
    from stereo_unc.evaluation.evaluate import metric_disparity

    d = metric_disparity(pred)
    ok = np.flatnonzero((np.isfinite(gt) & np.isfinite(d)).ravel())
    idx = np.random.default_rng(zlib.crc32(path.name.encode())).choice(ok, min(n, ok.size), replace=False)
    g = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY).astype(np.float32)
    mean = cv2.blur(g, (7, 7))
    tex = np.sqrt(np.maximum(cv2.blur(g * g, (7, 7)) - mean * mean, 0))
    chroma = float(np.abs(left.astype(np.float32) - left.mean(2, keepdims=True)).mean())
    noise = (pred.meta.get("denoise") or {}).get("noise_sigma")
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, err=np.abs(d.ravel()[idx] - gt.ravel()[idx]), q68=pred.intervals["68"].ravel()[idx],
             q95=pred.intervals["95"].ravel()[idx], V=pred.total.ravel()[idx], tex=tex.ravel()[idx],
             disp=d.ravel()[idx], width=left.shape[1], height=left.shape[0], chroma=chroma,
             noise=np.nan if noise is None else float(noise), md=float(pred.meta.get("max_disp") or np.nan),
             img_tex=float(np.median(tex)))


def val_scenes(root: str, per_kind: int | None) -> list[Any]:
    from stereo_unc.training.realdev import split

    val = split(root)["val"]
    if per_kind:
        val = [s for s in val if [x.name for x in val if x.kind == s.kind].index(s.name) < per_kind]
    return val


def run(a: argparse.Namespace) -> dict[str, Any]:
    import torch

    from stereo_unc.data.synthetic import render_pair
    from stereo_unc.inference.predictor import Predictor
    from stereo_unc.training.realdev import copy_of

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    parts = set(a.parts.split(","))
    sigmas = [float(x) for x in a.sigmas.split(",")]
    pr = Predictor(a.weights, threads=1)
    rows: list[dict[str, Any]] = []

    def log(rec: dict[str, Any]) -> None:
        rows.append(rec)
        print(json.dumps(rec), flush=True)

    def predict(left: np.ndarray, right: np.ndarray, md: int | None, intervals: bool) -> tuple[Any, float]:
        t = time.perf_counter()
        p = pr.predict(left, right, max_disp=md, intervals=LEVELS if intervals else ())
        return p, time.perf_counter() - t

    if "noise" in parts or "borders" in parts:
        for seed in [int(x) for x in a.seeds.split(",")]:
            s = render_pair(seed)
            for sigma in sigmas if "noise" in parts else [0.0]:
                left, right = add_noise(s["left"], sigma, f"synth/{seed}/left"), add_noise(s["right"], sigma,
                                                                                          f"synth/{seed}/right")
                p, sec = predict(left, right, None, False)
                rec: dict[str, Any] = {"part": "noise", "kind": "synthetic", "name": f"seed{seed}", "sigma": sigma,
                                       "seconds": round(sec, 2), "denoise": p.meta.get("denoise"),
                                       **shares(p.aleatoric, p.epistemic)}
                log(rec)
                if sigma == 0 and "borders" in parts:
                    m = gt_masks(s["left"], s["disp"], occ=s["occ"])
                    log({"part": "borders", "kind": "synthetic", "name": f"seed{seed}",
                         **{k: shares(p.aleatoric, p.epistemic, v) for k, v in m.items()}})
    val = val_scenes(a.root, a.per_kind)
    for sc in val:
        md0 = 192 if sc.kind == "kitti" else None
        left, right, gt = sc.load()
        p, sec = predict(left, right, md0, "coverage" in parts or "shift" in parts)
        base = {"kind": sc.kind, "name": sc.name}
        if "noise" in parts:
            log({"part": "noise", **base, "sigma": 0.0, "seconds": round(sec, 2), **shares(p.aleatoric, p.epistemic)})
        if "shift" in parts or "coverage" in parts:
            log({"part": "shift", **base, "case": "clean", "seconds": round(sec, 2),
                 **shares(p.aleatoric, p.epistemic), **coverage(p, gt)})
            if a.samples:
                save_samples(Path(a.samples) / f"val-{sc.kind}-{sc.name}-clean.npz", p, left, gt)
        if "borders" in parts:
            m = gt_masks(left, gt)
            log({"part": "borders", **base, **{k: shares(p.aleatoric, p.epistemic, v) for k, v in m.items()}})
        if "noise" in parts:
            for sigma in [x for x in sigmas if x > 0]:
                pn, sec = predict(add_noise(left, sigma, f"{sc.kind}/{sc.name}/left"),
                                  add_noise(right, sigma, f"{sc.kind}/{sc.name}/right"), md0, False)
                log({"part": "noise", **base, "sigma": sigma, "seconds": round(sec, 2),
                     "denoise": pn.meta.get("denoise"), **shares(pn.aleatoric, pn.epistemic)})
        if "shift" in parts or "coverage" in parts:
            for case in SHIFTS:
                if case == "grey":
                    l2, r2, g2, md = grey(left), grey(right), gt, md0
                else:
                    l2, r2, g2 = copy_of(sc, case)
                    md = None
                ps, sec = predict(l2, r2, md, True)
                log({"part": "shift", **base, "case": case, "seconds": round(sec, 2),
                     **shares(ps.aleatoric, ps.epistemic), **coverage(ps, g2)})
                if a.samples:
                    save_samples(Path(a.samples) / f"val-{sc.kind}-{sc.name}-{case.replace(':', '')}.npz", ps, l2, g2)
    if getattr(a, "oakd", None) and "shift" in parts:
        from stereo_unc.io.images import read_pair

        lefts = sorted(Path(a.oakd).glob("*_left.png"))
        if not lefts:
            raise SystemExit(f"--oakd {a.oakd}: no NAME_left.png pairs there")
        for lp in lefts:
            left, right = read_pair(str(lp), str(lp.with_name(lp.name.replace("_left", "_right"))))
            p, sec = predict(left, right, None, False)
            log({"part": "shift", "kind": "oakd", "name": lp.name.replace("_left.png", ""), "case": "camera",
                 "seconds": round(sec, 2), **shares(p.aleatoric, p.epistemic)})
    return {"weights": a.weights, "sha256": pr.describe().get("sha256"), "sigmas": sigmas, "rows": rows,
            "summary": summarise(rows, sigmas)}


def _mean(vals: list[float]) -> float | None:
    v = [x for x in vals if x is not None and np.isfinite(x)]
    return float(np.mean(v)) if v else None


def summarise(rows: list[dict[str, Any]], sigmas: list[float]) -> dict[str, Any]:
    """Per kind: noise curves and their monotonicity, shift shares and coverage, border shares."""
    out: dict[str, Any] = {"noise": {}, "shift": {}, "borders": {}}
    kinds = sorted({r["kind"] for r in rows})
    for kind in kinds:
        nz = [r for r in rows if r["part"] == "noise" and r["kind"] == kind]
        if nz:
            curve = {}
            for key in ("median_aleatoric", "median_epistemic", "aleatoric_share"):
                curve[key] = [_mean([r.get(key) for r in nz if r["sigma"] == s]) for s in sigmas]
            names = sorted({r["name"] for r in nz})
            mono = {}
            for key in ("median_aleatoric", "aleatoric_share"):
                ok = 0
                for n in names:
                    v = [next((r.get(key) for r in nz if r["name"] == n and r["sigma"] == s), None) for s in sigmas]
                    ok += all(x is not None for x in v) and all(b > c for c, b in zip(v, v[1:], strict=False))
                mono[key] = {"images_monotone": int(ok), "images": len(names),
                             "mean_monotone": all(b > c for c, b in zip(curve[key], curve[key][1:], strict=False)
                                                  if b is not None and c is not None)}
            out["noise"][kind] = {"sigmas": sigmas, **curve, "monotone": mono}
        sh = [r for r in rows if r["part"] == "shift" and r["kind"] == kind]
        if sh and kind == "oakd":
            clean = [1 - r["aleatoric_share"] for r in rows if r["part"] == "shift" and r["case"] == "clean"]
            share = [1 - r["aleatoric_share"] for r in sh]
            out["shift"][kind] = {"camera": {"scenes": len(sh), "epistemic_share": _mean(share),
                                             "median_epistemic_share": float(np.median(share)),
                                             "pairs_share_above_clean_mean": int(sum(x > _mean(clean) for x in share)),
                                             "clean_mean": _mean(clean),
                                             **{k: _mean([r[k] for r in sh]) for k in
                                                ("median_aleatoric", "median_epistemic")}}}
        elif sh:
            rec = {}
            for case in ["clean", *SHIFTS]:
                rs = [r for r in sh if r["case"] == case]
                if rs:
                    rec[case] = {"scenes": len(rs), "epistemic_share": _mean([1 - r["aleatoric_share"] for r in rs]),
                                 **{k: _mean([r[k] for r in rs]) for k in
                                    ("median_aleatoric", "median_epistemic", "cov68", "cov95", "median_q68",
                                     "median_q95", "epe", "spearman")}}
            names = sorted({r["name"] for r in sh})
            for case in SHIFTS:
                if case in rec:
                    up = 0
                    for n in names:
                        c = next((r for r in sh if r["name"] == n and r["case"] == "clean"), None)
                        s = next((r for r in sh if r["name"] == n and r["case"] == case), None)
                        up += bool(c and s and s["aleatoric_share"] < c["aleatoric_share"])
                    rec[case]["scenes_epistemic_share_up"] = up
            out["shift"][kind] = rec
        bd = [r for r in rows if r["part"] == "borders" and r["kind"] == kind]
        if bd:
            rec = {m: {"aleatoric_share": _mean([r[m].get("aleatoric_share") for r in bd]),
                       "median_aleatoric": _mean([r[m].get("median_aleatoric") for r in bd]),
                       "median_epistemic": _mean([r[m].get("median_epistemic") for r in bd]),
                       "pixels": int(sum(r[m]["pixels"] for r in bd))} for m in ("occluded", "edge", "interior")}
            rec["scenes_edge_above_interior"] = sum(
                (r["edge"].get("aleatoric_share") or 0) > (r["interior"].get("aleatoric_share") or 1) for r in bd)
            rec["scenes_occluded_above_interior"] = sum(
                (r["occluded"].get("aleatoric_share") or 0) > (r["interior"].get("aleatoric_share") or 1) for r in bd)
            rec["scenes"] = len(bd)
            out["borders"][kind] = rec
    return out


def _f(v: Any, nd: int = 3) -> str:
    if v is None:
        return "-"
    if isinstance(v, float) and (abs(v) < 1e-2 or abs(v) >= 1e4) and v != 0:
        return f"{v:.2e}"
    return f"{v:.{nd}f}" if isinstance(v, float) else str(v)


def markdown(res: dict[str, Any]) -> str:
    s = res["summary"]
    lines = [f"# Uncertainty split and coverage of `{res['weights']}` (sha256 {str(res['sha256'])[:12]}...)", "",
             "Made by `python benchmarks/uncertainty_split.py` (module docstring: what each part measures). "
             "Medians are over the pixels of an image, then averaged over images; share = median per-pixel "
             "a / (a + e).", ""]
    if s["noise"]:
        lines += ["## 1. Noise of known sigma (grey levels, both views)", "",
                  "| data | sigma | median aleatoric px^2 | median epistemic px^2 | aleatoric share |",
                  "|---|---|---|---|---|"]
        for kind, c in s["noise"].items():
            for i, sg in enumerate(c["sigmas"]):
                lines.append(f"| {kind} | {sg:g} | {_f(c['median_aleatoric'][i])} | {_f(c['median_epistemic'][i])} | "
                             f"{_f(c['aleatoric_share'][i], 4)} |")
        lines += ["", "| data | aleatoric rises at every step (mean / images) "
                  "| share rises at every step (mean / images) |",
                  "|---|---|---|"]
        for kind, c in s["noise"].items():
            m = c["monotone"]
            ma = m["median_aleatoric"]
            lines.append(f"| {kind} | {ma['mean_monotone']} / {ma['images_monotone']}"
                         f" of {m['median_aleatoric']['images']} | {m['aleatoric_share']['mean_monotone']} / "
                         f"{m['aleatoric_share']['images_monotone']} of {m['aleatoric_share']['images']} |")
        lines.append("")
    if s["shift"]:
        lines += ["## 2. Shift of content and 4. coverage (product's 68 / 95 % half-widths)", "",
                  "| data | case | n | epistemic share | scenes share up vs clean | median aleatoric "
                  "| median epistemic | cov68 | cov95 | median q68 px | EPE | Spearman |", "|" + "---|" * 12]
        for kind, c in s["shift"].items():
            for case, r in c.items():
                if kind == "oakd":
                    lines.append(f"| {kind} | {case} | {r['scenes']} | {_f(r['epistemic_share'], 4)} | "
                                 f"{r['pairs_share_above_clean_mean']} above the clean mean {_f(r['clean_mean'], 4)} "
                                 f"| {_f(r['median_aleatoric'])} | {_f(r['median_epistemic'])} | - | - | - | - | - |")
                    continue
                lines.append(f"| {kind} | {case} | {r['scenes']} | {_f(r['epistemic_share'], 4)} | "
                             f"{r.get('scenes_epistemic_share_up', '-')} | {_f(r['median_aleatoric'])} | "
                             f"{_f(r['median_epistemic'])} | {_f(r['cov68'])} | {_f(r['cov95'])} | "
                             f"{_f(r['median_q68'])} | {_f(r['epe'])} | {_f(r['spearman'])} |")
        lines.append("")
    if s["borders"]:
        lines += ["## 3. Occlusion borders vs textured interior (GT-derived masks)", "",
                  "| data | mask | pixels | aleatoric share | median aleatoric | median epistemic |",
                  "|---|---|---|---|---|---|"]
        for kind, c in s["borders"].items():
            for m in ("occluded", "edge", "interior"):
                r = c[m]
                lines.append(f"| {kind} | {m} | {r['pixels']} | {_f(r['aleatoric_share'], 4)} | "
                             f"{_f(r['median_aleatoric'])} | {_f(r['median_epistemic'])} |")
        lines += ["", "| data | scenes | edge share > interior | occluded share > interior |", "|---|---|---|---|"]
        for kind, c in s["borders"].items():
            lines.append(f"| {kind} | {c['scenes']} | {c['scenes_edge_above_interior']} | "
                         f"{c['scenes_occluded_above_interior']} |")
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--parts", default="noise,shift,borders,coverage")
    ap.add_argument("--sigmas", default="0,2,4,8")
    ap.add_argument("--seeds", default="0,1,2,3", help="synthetic pairs (render_pair seeds)")
    ap.add_argument("--per-kind", type=int, default=None, help="only the first N validation scenes of each kind")
    ap.add_argument("--weights", default="default")
    ap.add_argument("--root", default=str(SHARED / "real-dev"))
    ap.add_argument("--oakd", default=None, help="folder of the OAK-D pairs (NAME_left.png / NAME_right.png)")
    ap.add_argument("--samples", default=None,
                    help="also save 3,000 GT pixels of each clean / shifted prediction here (npz: errors, "
                         "half-widths, cues), for fitting a calibration elsewhere")
    add_output_args(ap)
    a = ap.parse_args()
    check_outputs(a)
    res = run(a)
    text = markdown(res)
    print(text)
    write_outputs(a, res, text)


if __name__ == "__main__":
    main()
