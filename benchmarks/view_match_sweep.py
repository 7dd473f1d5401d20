"""How the right view should be tone-mapped onto the left (stereo_unc.inference.view_match), chosen on the real-dev
TRAIN scenes, clean and under the seeded exposure corruptions.

    python benchmarks/view_match_sweep.py [--corrupt exposure:1,exposure:3,exposure:5] [--scenes N] --out ROWS.jsonl \
        [--overwrite]
    python benchmarks/view_match_sweep.py --summarise ROWS.jsonl [--thresholds 12,20,30,40]

For every train scene, clean and under each corruption (both views, stereo_unc.evaluation.corrupt), one JSON line:
the views' histogram difference ``w1`` and the EPE of SGBM and of the default (its own view matching switched off,
its other steps on) on four right views: as given (``none``), whole-histogram matched (``hist``, the rule before
2026-12-21 from 12 grey levels; the model only where w1 >= 12), tone-mapped at correspondences from the view as
given (``points``) and from the histogram-matched view (``points_hist``; the model only where w1 >= 12).
``--summarise`` applies each threshold T post hoc (start from the histogram-matched view where w1 >= T) and prints,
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
#: a (kind, condition) cell may be this much worse than the rule before
CELL_SLACK = 1.01


def sweep(a: argparse.Namespace) -> None:
    from realdev_eval import epe

    from stereo_unc.evaluation.corrupt import parse_corruptions
    from stereo_unc.inference.predictor import Predictor
    from stereo_unc.inference.view_match import histogram_difference, match_to, match_views

    sgbm, model = Predictor("sgbm", threads=a.threads), Predictor("default", threads=a.threads, view_match=False)
    with row_writer(a.out, a.overwrite) as write:
        for s in train_scenes(a.root, a.scenes):
            left, right, gt = s.load()
            md = 192 if s.kind == "kitti" else None
            for c in [None, *parse_corruptions(a.corrupt)]:
                lc, rc = (left, right) if c is None else c.apply(left, right, f"{s.kind}/{s.name}")
                w1 = histogram_difference(lc, rc)
                views = {"none": rc, "hist": match_to(rc, lc), "points": match_views(lc, rc, float("inf"))[0],
                         "points_hist": match_views(lc, rc, 0.0)[0]}
                row = {"name": s.name, "kind": s.kind, "cond": "clean" if c is None else c.label, "w1": w1}
                for k, rv in views.items():
                    row[f"sgbm_{k}"] = epe(sgbm.predict(lc, rv, max_disp=md), gt)
                    if k in ("none", "points") or w1 >= BEFORE:
                        row[f"model_{k}"] = epe(model.predict(lc, rv, max_disp=md), gt)
                write(row)


def _rules(t: float) -> dict[str, Callable[[dict, str], float]]:
    return {"none": lambda r, m: r[f"{m}_none"],
            "before": lambda r, m: r[f"{m}_hist"] if r["w1"] >= BEFORE else r[f"{m}_none"],
            f"T {t:g}": lambda r, m: r[f"{m}_points_hist"] if r["w1"] >= t else r[f"{m}_points"]}


def summarise(paths: list[str], thresholds: list[float]) -> str:
    rows = load_rows(paths)
    cells = sorted({(r["kind"], r["cond"]) for r in rows})
    out = [f"{len(rows)} rows; cells: " + " ".join(f"{k}/{c}" for k, c in cells)]
    for m in ("sgbm", "model"):
        out.append(f"{m} EPE per cell; rows > 1.1x SGBM on the pair as given; cells > 1 % worse than the rule before")
        for t in thresholds:
            rules = _rules(t)
            for name, f in rules.items():
                if name != f"T {t:g}" and t != thresholds[0]:
                    continue
                means = {k: np.mean([f(r, m) for r in rows if (r["kind"], r["cond"]) == k]) for k in cells}
                before = {k: np.mean([rules["before"](r, m) for r in rows if (r["kind"], r["cond"]) == k])
                          for k in cells}
                bad = sum(f(r, m) > WORSE * r["sgbm_none"] for r in rows)
                worse = sum(means[k] > CELL_SLACK * before[k] for k in cells)
                out.append(f"  {name:8s} rows {bad:3d} cells {worse:2d}: " + " ".join(f"{means[k]:.3f}" for k in cells))
    return "\n".join(out)


def main() -> None:
    ap = arguments(__doc__, "exposure:1,exposure:3,exposure:5", "12,20,30,40")
    dispatch(ap, ap.parse_args(), summarise, sweep)


if __name__ == "__main__":
    run(main)
