"""From which histogram difference the right view should be matched to the left (stereo_unc.inference.view_match),
chosen on the real-dev TRAIN scenes, clean and under the seeded exposure corruptions.

    python benchmarks/view_match_sweep.py [--corrupt exposure:1,exposure:3,exposure:5] [--scenes N] --out ROWS.jsonl \
        [--overwrite]
    python benchmarks/view_match_sweep.py --summarise ROWS.jsonl [--thresholds 0,4,8,12,15,20]

For every train scene, clean and under each corruption (both views, stereo_unc.evaluation.corrupt): the views'
histogram difference, SGBM's EPE on the pair as given, the default's EPE with the pair as given and with the right
view always matched to the left (the predictor's own matching switched off, its other steps on). One JSON line per
(scene, condition). ``--summarise`` applies each threshold T post hoc (match only rows whose difference is >= T) and
prints the rows more than 10 % worse than SGBM, the (kind, condition) cells more than 1 % worse than never
matching, and the mean EPE per cell.
"""

from __future__ import annotations

import argparse
from collections import defaultdict

import numpy as np
from train_sweep import WORSE, arguments, dispatch, load_rows, row_writer, run, train_scenes

#: a (kind, condition) cell may be this much worse than never matching
CELL_SLACK = 1.01


def sweep(a: argparse.Namespace) -> None:
    from realdev_eval import epe

    from stereo_unc.evaluation.corrupt import parse_corruptions
    from stereo_unc.inference.predictor import Predictor
    from stereo_unc.inference.view_match import histogram_difference, match_to

    sgbm, model = Predictor("sgbm", threads=a.threads), Predictor("default", threads=a.threads, view_match=False)
    with row_writer(a.out, a.overwrite) as write:
        for s in train_scenes(a.root, a.scenes):
            left, right, gt = s.load()
            md = 192 if s.kind == "kitti" else None
            for c in [None, *parse_corruptions(a.corrupt)]:
                lc, rc = (left, right) if c is None else c.apply(left, right, f"{s.kind}/{s.name}")
                rm = match_to(rc, lc)
                write({"name": s.name, "kind": s.kind, "cond": "clean" if c is None else c.label,
                       "w1": histogram_difference(lc, rc), "w1_after": histogram_difference(lc, rm),
                       "sgbm": epe(sgbm.predict(lc, rc, max_disp=md), gt),
                       "none": epe(model.predict(lc, rc, max_disp=md), gt),
                       "match": epe(model.predict(lc, rm, max_disp=md), gt)})


def summarise(paths: list[str], thresholds: list[float]) -> str:
    rows = load_rows(paths)
    cells = sorted({(r["kind"], r["cond"]) for r in rows})
    out = [f"{len(rows)} rows; cells: " + " ".join(f"{k[0]}/{c}" for k, c in cells)]
    for t in [*thresholds, float("inf")]:
        def pick(r: dict, t: float = t) -> float:
            return r["match"] if r["w1"] >= t else r["none"]
        by = defaultdict(list)
        for r in rows:
            by[(r["kind"], r["cond"])].append((pick(r), r["none"]))
        means = {k: (np.mean([x for x, _ in v]), np.mean([y for _, y in v])) for k, v in by.items()}
        bad = sum(pick(r) > WORSE * r["sgbm"] for r in rows)
        worse = sum(m > CELL_SLACK * n for m, n in means.values())
        clean = sum(r["w1"] >= t for r in rows if r["cond"] == "clean")
        label = "never" if t == float("inf") else f"T {t:g}"
        out.append(f"{label}: rows > 1.1x SGBM {bad}, cells > 1 % worse than never {worse}, clean pairs matched "
                   f"{clean}; " + " ".join(f"{means[k][0]:.2f}" for k in cells))
    return "\n".join(out)


def main() -> None:
    ap = arguments(__doc__, "exposure:1,exposure:3,exposure:5", "0,4,6,8,10,12,15,20")
    dispatch(ap, ap.parse_args(), summarise, sweep)


if __name__ == "__main__":
    run(main)
