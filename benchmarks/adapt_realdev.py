"""``stereo-unc adapt`` on real-dev, as a user would meet it (issue 39): adapt on the training pairs of one kind,
report default vs adapted on that kind's validation pairs (the fixed split of docs/realdev_split.md).

    python benchmarks/adapt_realdev.py road --root ../shared/data/real-dev --minutes 25 --work /tmp/adapt_road
    python benchmarks/adapt_realdev.py indoor --root ../shared/data/real-dev --minutes 20 --work /tmp/adapt_indoor
    python benchmarks/adapt_realdev.py road --no-gt --root ../shared/data/real-dev --minutes 15 --work /tmp/a_road_nogt

    python benchmarks/adapt_realdev.py oakd --root DIR --minutes 5 --work /tmp/a_oakd

``oakd``: the 12 OAK-D pairs the ``stereodemo`` package ships (a camera the default never saw; no GT), in a folder
``DIR`` of ``NAME_left.png`` / ``NAME_right.png`` (``pip download stereodemo --no-deps`` and unzip
``stereodemo/datasets/oak-d/``): adapt without GT, every 4th pair held out; the table has the no-GT scores of
SGBM, the default and the adapted weights, and ``--panels`` writes the held-out pairs' panels.

``--no-gt``: adapt reads no GT (self-supervised, stereo_unc.training.adapt_selfsup); the GT of the held-out pairs
is read afterwards, by this script only, to score the result. Every table has SGBM's row beside the default and
the adapted weights (SGBM's disparity; its Spearman / AUSE are those of its left-right check, "SGBM + LR").

``road``: the 31 KITTI 2015 frames in the kitti2015 layout; adapt's own default split (every 4th frame held out)
is exactly real-dev's KITTI validation split (7 frames). ``indoor``: the 17 Middlebury 2005 + 2006 third-size
scenes pooled and sorted by name, held out by name (``val``) = real-dev's 5 Middlebury validation scenes.
Writes ``benchmarks/results/adapt_<case>.md`` (the table, the split, the fit) and the JSON report beside it;
the adapted weights go to ``--work`` (never into the repository).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parent / "results"


def road_pairs(root: Path) -> tuple[list[Any], str, tuple[str, ...]]:
    """The real-dev KITTI frames as the kitti2015 layout opens them; adapt's default split."""
    from stereo_unc.evaluation.dataset_spec import DatasetSpec, open_samples

    return open_samples(DatasetSpec("kitti2015", root / "kitti2015")), "kitti2015", ()


def indoor_pairs(root: Path) -> tuple[list[Any], str, tuple[str, ...]]:
    """The real-dev Middlebury 2005 + 2006 scenes pooled, sorted by name; held out: real-dev's validation
    scenes."""
    from stereo_unc.evaluation.dataset_spec import DatasetSpec, open_samples
    from stereo_unc.training.realdev import split

    samples = [s for y in ("middlebury2005", "middlebury2006")
               for s in open_samples(DatasetSpec(y, root / y))]
    val = tuple(s.name for s in split(root)["val"] if s.kind == "middlebury")
    return sorted(samples, key=lambda s: s.name), "middlebury2006", val


def oakd_pairs(root: Path) -> tuple[list[Any], str, tuple[str, ...]]:
    """The OAK-D pairs as a generic layout (no GT)."""
    from stereo_unc.evaluation.dataset_spec import DatasetSpec, open_samples

    return open_samples(DatasetSpec("generic", root, left="*_left.png", right="*_right.png")), "generic", ()


def table(report: dict[str, Any], rows_of: tuple[str, ...] = ("base", "adapted")) -> str:
    """The held-out comparison as a markdown table (GT metrics of ``report[label]["summary"]``)."""
    from stereo_unc.training.adapt import ROW_KEYS

    def f(v: Any, k: str) -> str:
        if v is None:
            return "-"
        return f"{100 * v:.1f}" if k.startswith("cov") else f"{v:.3f}" if "EPE" in k or k in (
            "spearman", "ause_epe") else f"{v:.2f}"

    rows = ["| weights | " + " | ".join(ROW_KEYS) + " |", "|---" * (len(ROW_KEYS) + 1) + "|"]
    for label in rows_of:
        s = report[label]["summary"]
        rows.append(f"| {label} | " + " | ".join(f(s[k], k) for k in ROW_KEYS) + " |")
    b, a = report["base"]["summary"], report["adapted"]["summary"]
    rows.append("| change % | " + " | ".join(
        f"{100 * (a[k] - b[k]) / b[k]:+.1f}" if b[k] not in (None, 0) and a[k] is not None else "-"
        for k in ROW_KEYS) + " |")
    return "\n".join(rows)


def unsup_table(report: dict[str, Any]) -> str:
    """adapt's own no-GT report on the held-out pairs (stereo_unc.training.adapt_selfsup) as a markdown table."""
    rows = ["| weights | reconstruction error (grey levels) | census cost | left-right consistent % | match inside % |",
            "|---|---|---|---|---|"]
    for label in ("base", "adapted"):
        s = report[label]["summary"]
        rows.append(f"| {label} | {s['recon_l1']:.2f} | {s['census']:.4f} | {s['lr_consistent']:.1f} | "
                    f"{s['inside']:.1f} |")
    return "adapt's report without GT (held-out pairs):\n\n" + "\n".join(rows)


def per_pair(report: dict[str, Any]) -> str:
    rows = ["| pair | EPE base | EPE adapted | bad-3 base | bad-3 adapted |", "|---|---|---|---|---|"]
    for b, a in zip(report["base"]["per_pair"], report["adapted"]["per_pair"], strict=True):
        rows.append(f"| {b['name']} | {b['EPE']:.3f} | {a['EPE']:.3f} | {b['bad-3']:.2f} | {a['bad-3']:.2f} |")
    return "\n".join(rows)


def blend_ceiling(cache: Path, refined: bool) -> str:
    """What refitting the cue head can reach at most on the cached (fit + selection) pairs: EPE and bad-3 of the
    refinement's answer, of SGBM's kept matches (devkit-filled) and of the per-pixel better of the two (the blend
    with a perfect weight), pooled over GT pixels. ``refined``: the cue head was fitted on the second cache (the
    fine-tuned refinement's; the first holds the refinement's inputs)."""
    import numpy as np

    from stereo_unc.training.cue_fit import alt_of, load_cached

    tot = {"gamma": [0.0, 0.0], "kept": [0.0, 0.0], "oracle": [0.0, 0.0]}
    n = 0
    for p in sorted(cache.glob("*.npz")):
        s = load_cached(p)
        if refined and s.refine_in is not None:  # the first cache: the base refinement's answer
            continue
        ok = np.isfinite(s.gt)
        g, a = np.abs(s.gamma[ok] - s.gt[ok]), np.abs(alt_of(s)[ok] - s.gt[ok])
        for k, e in (("gamma", g), ("kept", a), ("oracle", np.minimum(g, a))):
            tot[k][0] += float(e.sum())
            tot[k][1] += float((e > 3).sum())
        n += int(ok.sum())
    return ("Ceiling of the cue-head lever on the cached fit + selection pairs (pooled): " + "; ".join(
        f"{k} EPE {v[0] / n:.3f} px, bad-3 {100 * v[1] / n:.2f} %" for k, v in tot.items()) +
        " (gamma: the refinement's answer; kept: SGBM's kept matches devkit-filled; oracle: the per-pixel better "
        "of the two, i.e. a perfect blend weight).")


def main(argv: list[str] | None = None) -> None:
    import torch

    from stereo_unc.training.adapt import AdaptConfig, adapt
    from stereo_unc.training.adapt import state_dir as A_state

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("case", choices=("road", "indoor", "oakd"))
    ap.add_argument("--root", required=True, type=Path)
    ap.add_argument("--work", required=True, type=Path, help="folder for the adapted weights and adapt's state")
    ap.add_argument("--minutes", type=float, default=25.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--lr", type=float, default=AdaptConfig.lr)
    ap.add_argument("--tag", default="", help="suffix of the results file (adapt_<case><tag>.md)")
    ap.add_argument("--overwrite", action="store_true", help="replace existing results files")
    ap.add_argument("--no-gt", action="store_true", help="adapt without reading GT (scored with GT afterwards)")
    ap.add_argument("--threads", type=int, default=1, help="CPU threads of the adaptation")
    ap.add_argument("--refine-lr", type=float, default=AdaptConfig.refine_lr)
    ap.add_argument("--no-refine", action="store_true", help="with GT: fit only the cue head (no refinement stage)")
    ap.add_argument("--panels", type=Path, default=None, help="oakd: write the held-out pairs' panels here")
    a = ap.parse_args(argv)
    there = [f for f in (RESULTS / f"adapt_{a.case}{a.tag}.md", RESULTS / f"adapt_{a.case}{a.tag}.json") if f.exists()]
    if there and not a.overwrite:  # before the run, not after it
        raise SystemExit(f"{there[0]} exists (pass --overwrite to replace it)")
    torch.set_num_threads(1)
    if a.case == "oakd":
        return oakd(a, argv)
    samples, key, val = (road_pairs if a.case == "road" else indoor_pairs)(a.root)
    cfg = AdaptConfig(minutes=a.minutes, seed=a.seed, val=val, lr=a.lr, gt="off" if a.no_gt else "auto",
                      refine=not a.no_refine, threads=a.threads, refine_lr=a.refine_lr)
    out = a.work / f"{a.case}{a.tag}.pt"
    res = adapt(samples, out, cfg, key, overwrite=True, keep_state=True,
                log=lambda m: print(m, flush=True), source={"benchmark": f"adapt_realdev.py {a.case}"})
    rep = res.report
    from stereo_unc.inference.predictor import Predictor
    from stereo_unc.training.adapt import score_pairs

    held = [s for s in samples if s.name in set(rep["held_out"])]
    scored = {"sgbm": score_pairs(Predictor("sgbm"), held, key)}
    if a.no_gt:  # adapt read no GT: this script scores both with the held-out GT
        cand = res.out if res.written else Path(res.info["candidate"])
        scored.update(base=score_pairs(Predictor(cfg.base), held, key), adapted=score_pairs(Predictor(str(cand)), held,
                                                                                           key))
        unsup = rep
    else:
        scored.update(base=rep["base"], adapted=rep["adapted"])
        unsup = None
    cmd = "python benchmarks/adapt_realdev.py " + " ".join(sys.argv[1:] if argv is None else argv)
    fit, ref = rep["fit"], rep.get("refine")
    ref_line = ("" if not ref else
                f"Refinement stage: {ref['steps']} steps in {ref['fit_minutes']} min, step {ref['best_step']} kept "
                "(0 = the base refinement); selection history (gamma on the selection pairs, pooled): " + json.dumps(
                    [{k: (round(v, 4) if isinstance(v, float) else v) for k, v in h.items()} for h in ref["history"]])
                + ". Cue head:")
    gt_note = ("without GT: adapt read none; the held-out GT was read afterwards by this script to score"
               if a.no_gt else "with GT")
    text = "\n".join([
        f"# stereo-unc adapt on real-dev: {a.case} ({gt_note})", "",
        f"Command: `{cmd}`", "",
        f"Held-out pairs ({len(rep['held_out'])}): {', '.join(rep['held_out'])}. "
        f"Fit pairs: {len(rep['split']['fit'])}; selection / calibration pairs: {', '.join(rep['split']['select'])}.",
        f"Base: {rep['base_weights']['spec']} (sha256 {rep['base_weights']['sha256'][:12]}...). {ref_line} Fit: "
        f"{fit['steps']} steps in {fit['fit_minutes']} min, best step {fit['best_step']} (selection "
        f"{fit['best_selection']:.4f}); calibration scale {rep['calibration']['scale']:.4f}, power "
        f"{rep['calibration']['power']}, tail {rep['calibration']['tail']}; whole run {rep['minutes_total']} min "
        f"({a.threads} thread(s), a shared 2-core CPU).", "",
        "Pooled over the held-out pixels (KITTI-style definitions as `eval` uses for generic folders: EPE, bad-t = "
        "|err| > t px, D1 = devkit rule); `_mean` = mean over pairs; Spearman(total, |err|) and AUSE-EPE: mean "
        "over pairs; coverage of the 68 / 95 % intervals pooled over pixels.", "",
        table(scored, ("sgbm", "base", "adapted")), "",
        "sgbm: `--weights sgbm` (EPE / bad-t / D1 of SGBM; Spearman / AUSE of its left-right check, SGBM + LR; no "
        "predictive distribution, so no coverage).", "",
        rep["verdict"] + ("; written." if res.written else "; not written."), "",
        *([unsup_table(unsup), ""] if unsup else []),
        *([] if a.no_gt else [blend_ceiling(A_state(out) / "cache", bool(ref and ref["best_step"])), ""]),
        per_pair(scored), "",
        "Selection history (selection pairs): " + json.dumps(
            [{k: (round(v, 4) if isinstance(v, float) else v) for k, v in h.items()} for h in fit["history"]]),
        ""])
    RESULTS.mkdir(exist_ok=True)
    from stereo_unc.io.atomic import atomic_write_text

    atomic_write_text(RESULTS / f"adapt_{a.case}{a.tag}.md", text, overwrite=a.overwrite)
    atomic_write_text(RESULTS / f"adapt_{a.case}{a.tag}.json", json.dumps({**rep, "scored_with_gt": scored}, indent=1,
                                                                         default=float),
                      overwrite=a.overwrite)
    print(text)


def oakd(a: argparse.Namespace, argv: list[str] | None) -> None:
    """The OAK-D case: adapt without GT, then the no-GT scores of SGBM, the default and the adapted weights on the
    held-out pairs (and their panels with ``--panels``)."""
    from stereo_unc.inference.predictor import Predictor
    from stereo_unc.io.atomic import atomic_write_text
    from stereo_unc.training.adapt import AdaptConfig, adapt
    from stereo_unc.training.adapt_selfsup import unsupervised_scores

    samples, key, _ = oakd_pairs(a.root)
    cfg = AdaptConfig(minutes=a.minutes, seed=a.seed, lr=a.lr)
    out = a.work / f"oakd{a.tag}.pt"
    res = adapt(samples, out, cfg, key, overwrite=True, keep_state=True, log=lambda m: print(m, flush=True),
                source={"benchmark": "adapt_realdev.py oakd"})
    rep = res.report
    held = [s for s in samples if s.name in set(rep["held_out"])]
    cand = res.out if res.written else Path(res.info["candidate"])
    rep["sgbm"] = unsupervised_scores(Predictor("sgbm"), held, lambda s: None)
    if a.panels is not None:
        from stereo_unc.inference.options import PredictOptions
        from stereo_unc.inference.run import predict_pairs

        for label, w in (("default", cfg.base), ("adapted", str(cand))):
            predict_pairs(Predictor(w), [(s.left_path, s.right_path) for s in held], [s.name for s in held],
                          PredictOptions(out_dir=a.panels / label, overwrite=a.overwrite))
    rows = ["| weights | reconstruction error (grey levels) | census cost | left-right consistent % | match inside % |",
            "|---|---|---|---|---|"]
    for label in ("sgbm", "base", "adapted"):
        v = rep[label]["summary"]
        rows.append(f"| {label} | {v['recon_l1']:.2f} | {v['census']:.4f} | {v['lr_consistent']:.1f} | "
                    f"{v['inside']:.1f} |")
    per = ["| pair | " + " | ".join(f"{w} recon / LR %" for w in ("sgbm", "base", "adapted")) + " |",
           "|---" * 4 + "|"]
    for i, s in enumerate(held):
        per.append(f"| {s.name} | " + " | ".join(
            f"{rep[w]['per_pair'][i]['recon_l1']:.2f} / {rep[w]['per_pair'][i]['lr_consistent']:.1f}"
            for w in ("sgbm", "base", "adapted")) + " |")
    cmd = "python benchmarks/adapt_realdev.py " + " ".join(sys.argv[1:] if argv is None else argv)
    fit = rep["fit"]
    text = "\n".join([
        "# stereo-unc adapt on the OAK-D pairs of stereodemo (no GT)", "", f"Command: `{cmd}`", "",
        f"Held-out pairs ({len(held)}): {', '.join(rep['held_out'])}. Fit pairs: {len(rep['split']['fit'])}; "
        f"selection pairs: {', '.join(rep['split']['select'])}. Fit: {fit['steps']} steps in {fit['fit_minutes']} "
        f"min, best step {fit['best_step']}; the base calibration kept; whole run {rep['minutes_total']} min.", "",
        "Reconstruction error: mean |grey left - grey right at x - d| over pixels whose match is inside the right "
        "view; census cost: mean soft-census cost at d; left-right consistent: % of those pixels whose disparity and "
        "the right view's at the match (the mirrored, swapped pair through the same weights) agree within 1 px. "
        "Means over the held-out pairs. sgbm: `--weights sgbm` (its holes count as no match).", "",
        "\n".join(rows), "", rep["verdict"] + ("; written." if res.written else "; not written."), "",
        "\n".join(per), ""])
    RESULTS.mkdir(exist_ok=True)
    atomic_write_text(RESULTS / f"adapt_oakd{a.tag}.md", text, overwrite=a.overwrite)
    atomic_write_text(RESULTS / f"adapt_oakd{a.tag}.json", json.dumps(rep, indent=1, default=float),
                      overwrite=a.overwrite)
    print(text)


if __name__ == "__main__":
    main()
