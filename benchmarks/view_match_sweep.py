"""How the right view should be tone-mapped onto the left (stereo_unc.inference.view_match), chosen on the real-dev
TRAIN scenes, clean and under the seeded exposure corruptions.

    python benchmarks/view_match_sweep.py [--corrupt exposure:1,exposure:3,exposure:5] [--scenes N] --out ROWS.jsonl \
        [--overwrite]
    python benchmarks/view_match_sweep.py --noise-only [--corrupt ...] --out NOISE.jsonl
    python benchmarks/view_match_sweep.py --summarise ROWS.jsonl [NOISE.jsonl] [--thresholds 12,20,30,40] \
        [--bands 0.4-2,0.4-3]

For every train scene, clean and under each corruption (both views, stereo_unc.evaluation.corrupt), one JSON line:
the views' histogram difference ``w1`` and the EPE of SGBM and of the default (its own view matching switched off,
its other steps on) on four right views: as given (``none``), whole-histogram matched (``hist``, the rule before
2026-12-21 from 12 grey levels; the model only where w1 >= 12), tone-mapped at correspondences from the view as
given (``points``) and from the histogram-matched view (``points_hist``; the model only where w1 >= 12).
``--summarise ROWS...`` (several files are merged by scene and condition; a file of rows with only ``noise``, the
pair's noise after the exposure gain, adds that column) applies each threshold T post hoc (start from the
histogram-matched view where w1 >= T) and each noise band of ``--bands`` (tone-map only pairs in it), and prints,
for SGBM's and the model's EPE, the mean per (kind, condition) cell, the rows more than 10 % worse than SGBM on the
pair as given, and the cells worse than the rule before.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

import numpy as np
from train_sweep import WORSE, arguments, dispatch, load_rows, row_writer, run, train_scenes

#: the rule before 2026-12-21: whole-histogram matching from this difference (grey levels)
BEFORE = 12.0
#: the noise band that lets every pair be tone-mapped
ANY = (0.0, float("inf"))
#: a (kind, condition) cell may be this much worse than the rule before
CELL_SLACK = 1.01


def sweep(a: argparse.Namespace) -> None:
    from realdev_eval import epe

    from stereo_unc.evaluation.corrupt import parse_corruptions
    from stereo_unc.inference.predictor import Predictor
    from stereo_unc.inference.view_match import HIST_START, histogram_difference, match_to, match_views, pair_noise

    sgbm, model = Predictor("sgbm", threads=a.threads), Predictor("default", threads=a.threads, view_match=False)
    with row_writer(a.out, a.overwrite) as write:
        for s in train_scenes(a.root, a.scenes):
            left, right, gt = s.load()
            md = 192 if s.kind == "kitti" else None
            for c in [None, *parse_corruptions(a.corrupt)]:
                lc, rc = (left, right) if c is None else c.apply(left, right, f"{s.kind}/{s.name}")
                row = {"name": s.name, "kind": s.kind, "cond": "clean" if c is None else c.label,
                       "noise": pair_noise(lc, rc)}
                if a.noise_only:
                    write(row)
                    continue
                w1 = row["w1"] = histogram_difference(lc, rc)
                views = {"none": rc, "hist": match_to(rc, lc), "points": match_views(lc, rc, float("inf"), ANY)[0],
                         "points_hist": match_views(lc, rc, 0.0, ANY, choose=False)[0]}
                if w1 >= HIST_START:  # below it the same view as "points"
                    views["points_chosen"] = match_views(lc, rc, HIST_START, ANY)[0]
                for k, rv in views.items():
                    row[f"sgbm_{k}"] = epe(sgbm.predict(lc, rv, max_disp=md), gt)
                    if k in ("none", "points") or w1 >= BEFORE:
                        row[f"model_{k}"] = epe(model.predict(lc, rv, max_disp=md), gt)
                write(row)


def _rules(thresholds: list[float], bands: list[tuple[float, float]],
           chosen: bool) -> dict[str, Callable[[dict, str], float]]:
    """Each rule's EPE of a row for SGBM or the model (``m``): none, the rule before, tone-mapping from the
    histogram-matched view from T grey levels on, and (at the package's HIST_START) tone-mapping only for pairs whose
    noise after the exposure gain is in a band [lo, hi) of grey levels (the rule before for the others); with
    ``chosen`` (rows have ``points_chosen``) the shipped rule: the package's band and choice of start."""
    from stereo_unc.inference.view_match import HIST_START, MAX_NOISE, MIN_NOISE

    def before(r: dict, m: str) -> float:
        return r[f"{m}_hist"] if r["w1"] >= BEFORE else r[f"{m}_none"]

    def points(t: float) -> Callable[[dict, str], float]:
        return lambda r, m: r[f"{m}_points_hist"] if r["w1"] >= t else r[f"{m}_points"]

    def gated(lo: float, hi: float) -> Callable[[dict, str], float]:
        return lambda r, m: points(HIST_START)(r, m) if lo <= r["noise"] < hi else before(r, m)

    def shipped(r: dict, m: str) -> float:  # the band, and the start chosen by the count of consistent matches
        if not MIN_NOISE <= r["noise"] < MAX_NOISE:
            return before(r, m)
        return r[f"{m}_points_chosen"] if r["w1"] >= HIST_START else r[f"{m}_points"]

    rules: dict[str, Callable[[dict, str], float]] = {"none": lambda r, m: r[f"{m}_none"], "before": before}
    rules.update({f"T {t:g}": points(t) for t in thresholds})
    rules.update({f"noise {lo:g}-{hi:g}": gated(lo, hi) for lo, hi in bands})
    if chosen:
        rules["shipped"] = shipped
    return rules


def summarise(paths: list[str], thresholds: list[float], bands: list[tuple[float, float]] | None = None) -> str:
    from stereo_unc.inference.view_match import HIST_START

    rows = [r for r in load_rows(paths) if "sgbm_none" in r]
    cells = sorted({(r["kind"], r["cond"]) for r in rows})
    rules = _rules(thresholds, bands or [], all("model_points_chosen" in r for r in rows if r["w1"] >= HIST_START))
    out = [f"{len(rows)} rows; cells: " + " ".join(f"{k}/{c}" for k, c in cells)]
    for m in ("sgbm", "model"):
        out.append(f"{m} EPE per cell; rows > 1.1x SGBM on the pair as given; cells > 1 % worse than the rule before")
        before = {k: np.mean([rules["before"](r, m) for r in rows if (r["kind"], r["cond"]) == k]) for k in cells}
        for name, f in rules.items():
            means = {k: np.mean([f(r, m) for r in rows if (r["kind"], r["cond"]) == k]) for k in cells}
            bad = sum(f(r, m) > WORSE * r["sgbm_none"] for r in rows)
            worse = sum(means[k] > CELL_SLACK * before[k] for k in cells)
            out.append(f"  {name:11s} rows {bad:3d} cells {worse:2d}: " + " ".join(f"{means[k]:.3f}" for k in cells))
    return "\n".join(out)


def main() -> None:
    ap = arguments(__doc__, "exposure:1,exposure:3,exposure:5", "12,20,30,40")
    ap.add_argument("--noise-only", action="store_true", help="rows of the pairs' noise alone (fast)")
    ap.add_argument("--bands", default="", help="noise bands to summarise, grey levels (e.g. 0.4-2,0.4-3)")
    a = ap.parse_args()
    bands = [(float(b.split("-")[0]), float(b.split("-")[1])) for b in a.bands.split(",") if b]
    dispatch(ap, a, lambda paths, thresholds: summarise(paths, thresholds, bands), sweep)


if __name__ == "__main__":
    run(main)
