"""Coverage of the half-width maps that ``predict --interval`` writes, per kind of scene and condition.

    python benchmarks/interval_coverage.py [--levels 0.68,0.95] [--split val] [--conditions clean,scale:0.5,...]
        [--no-fixtures] [--calibration S,P,T,C] [--threads 1] [--json OUT] [--md OUT] [--overwrite]

For each pair: ``Predictor.predict(..., intervals=levels)`` as ``predict --interval`` runs it (torch runtime, KITTI
at max_disp 192 except rescaled copies, Middlebury and rescaled copies with the automatic range), then the
fraction of GT pixels with |disparity - GT| <= q (the interval disparity -+ q), the median half-width, the
ranking of the total variance against |error| (Spearman, AUSE-EPE: stereo_unc.evaluation.evaluate.
uncertainty_for_image, as benchmarks/realdev_eval.py scores it) and the seconds the intervals took. The coverage
should equal ``eval``'s predictive coverage of the same pair (both are the calibrated mixture's central intervals).

``--split``: also these real-dev scenes, under each of ``--conditions`` (``clean``, ``grey``: luma in three
channels, ``scale:F``: both views and the GT resized, as benchmarks/unseen_conditions.py makes its cases; a
corruption spec of stereo_unc.classical.corrupt), via stereo_unc.training.real_calibration.condition_pair.
``--calibration S,P,T,C``: run with this calibration (scale, variance power, tail, texture power) instead of the
record's, e.g. to score an earlier one on the same code. The table (``--md``) is the mean over the images of each
(kind, condition) cell. ``--merge A.json,B.json``: no prediction; the rows of earlier runs (of one weights file
and calibration, e.g. the conditions split over two processes) into one table.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np
from realdev_eval import fixtures

from stereo_unc.cli.common import emit_json
from stereo_unc.evaluation.evaluate import metric_disparity, uncertainty_for_image
from stereo_unc.inference.intervals import check_levels, level_key
from stereo_unc.inference.predictor import Predictor


def score(p: Any, gt: np.ndarray, levels: tuple[float, ...]) -> dict[str, Any]:
    """Coverage and median half-width per level, EPE, Spearman and AUSE-EPE of one prediction on its GT."""
    d = metric_disparity(p)
    ok = np.isfinite(gt) & np.isfinite(d)
    err = np.abs(d - gt)[ok]
    u = uncertainty_for_image(d, gt, p.aleatoric, p.epistemic, None, curves=False)
    rec: dict[str, Any] = {"epe": float(err.mean()), "spearman": float(u["total"]["spearman"]),
                           "ause_epe": float(u["total"]["ause_epe"])}
    for lv in levels:
        q = p.intervals[level_key(lv)][ok]
        rec[f"cov{level_key(lv)}"] = float((err <= q).mean())
        rec[f"median_q{level_key(lv)}"] = float(np.median(q))
    return rec


def table(rows: list[dict[str, Any]], levels: tuple[float, ...]) -> list[dict[str, Any]]:
    """Mean over the images of each (kind, condition): coverage, median half-width, EPE, Spearman, AUSE-EPE."""
    keys = [f"cov{level_key(lv)}" for lv in levels] + [f"median_q{level_key(lv)}" for lv in levels]
    keys += ["epe", "spearman", "ause_epe"]
    cells: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in rows:
        cells.setdefault((r["kind"], r["condition"]), []).append(r)
    return [{"kind": k, "condition": c, "images": len(rs),
             **{key: float(np.mean([r[key] for r in rs])) for key in keys}} for (k, c), rs in cells.items()]


def markdown(cells: list[dict[str, Any]], levels: tuple[float, ...], head: str) -> str:
    """The per-(kind, condition) table as markdown, coverage in %, and the worst distance from nominal."""
    cov = [f"cov{level_key(lv)}" for lv in levels]
    lines = [head, "", "| kind | condition | images | " + " | ".join(f"{c} %" for c in cov)
             + " | median q68 px | EPE | Spearman | AUSE-EPE |", "|---" * (7 + len(cov)) + "|"]
    for c in cells:
        q68 = c.get("median_q68", float("nan"))
        lines.append(f"| {c['kind']} | {c['condition']} | {c['images']} | "
                     + " | ".join(f"{100 * c[k]:.1f}" for k in cov)
                     + f" | {q68:.3f} | {c['epe']:.3f} | {c['spearman']:.3f} | {c['ause_epe']:.3f} |")
    worst = max(abs(100 * c[f"cov{level_key(lv)}"] - 100 * lv) for c in cells for lv in levels)
    lines += ["", f"Worst cell: {worst:.1f} points from nominal."]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--levels", default="0.68,0.95")
    ap.add_argument("--split", default=None, choices=("val", "train"), help="also these real-dev scenes")
    ap.add_argument("--conditions", default="clean", help="comma-separated conditions of the --split scenes")
    ap.add_argument("--no-fixtures", action="store_true", help="leave out the shared fixtures")
    ap.add_argument("--calibration", default=None, help="S,P,T,C: scale, power, tail, texture power to run with")
    ap.add_argument("--weights", default="default")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--json", default=None)
    ap.add_argument("--md", default=None, help="the per-(kind, condition) table as markdown")
    ap.add_argument("--overwrite", action="store_true", help="replace existing --json / --md files")
    ap.add_argument("--merge", default=None, help="A.json,B.json: one table of these runs' rows (no prediction)")
    a = ap.parse_args()
    for out in (a.json, a.md):
        if out and out != "-" and Path(out).exists() and not a.overwrite:
            raise SystemExit(f"error: {out} exists; pass --overwrite to replace it")
    levels = check_levels([float(x) for x in a.levels.split(",")])
    if a.merge:
        merge(a.merge.split(","), a.json, a.md, a.overwrite)
        return
    items: list[tuple[str, str, str, Any]] = [] if a.no_fixtures else [(k, n, "clean", ld) for k, n, ld in fixtures()]
    if a.split:
        from realdev_eval import SHARED

        from stereo_unc.training.real_calibration import condition_pair
        from stereo_unc.training.realdev import split

        for cond in (c.strip() for c in a.conditions.split(",") if c.strip()):
            items += [(s.kind, s.name, cond, lambda s=s, c=cond: condition_pair(s, c))
                      for s in split(str(SHARED / "real-dev"))[a.split]]
    pr = Predictor(a.weights, threads=a.threads)
    if a.calibration:
        s, pw, t, c = (float(x) for x in a.calibration.split(","))
        pr.calibration_scale, pr.calibration_power, pr.calibration_tail, pr.calibration_texture_power = s, pw, t, c
    rows = []
    for kind, name, cond, load in items:
        got = load()
        left, right, gt = got[:3]
        md = got[3] if len(got) > 3 else (192 if "kitti" in kind else None)
        t0 = time.perf_counter()
        p = pr.predict(left, right, max_disp=md, intervals=levels)
        rec: dict[str, Any] = {"kind": kind, "name": name, "condition": cond,
                               "seconds": round(time.perf_counter() - t0, 2),
                               "interval_seconds": round(p.meta["timings_s"]["intervals"], 2),
                               "max_disp": p.meta.get("max_disp"), **score(p, gt, levels)}
        if "calibration_image" in p.meta:
            rec["calibration_image"] = p.meta["calibration_image"]
        rows.append(rec)
        print(" ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}" for k, v in rec.items()), flush=True)
    cal = pr.describe()
    calib = {k: cal.get(k) for k in ("calibration_scale", "calibration_power", "calibration_tail",
                                     "calibration_texture_power")}
    write({"weights": a.weights, "sha256": cal.get("sha256"), "calibration": calib, "levels": list(levels),
           "cells": table(rows, levels), "rows": rows}, a.json, a.md, a.overwrite)


def write(res: dict[str, Any], json_path: str | None, md_path: str | None, overwrite: bool) -> None:
    """The results as JSON (``json_path``) and their table as markdown (``md_path``, and printed)."""
    emit_json(res, json_path, overwrite=overwrite)
    head = (f"# Interval coverage of `{res['weights']}` per kind and condition\n\nCalibration {res['calibration']} "
            f"(sha256 {str(res['sha256'])[:12]}...). Made by `python benchmarks/interval_coverage.py` (module "
            f"docstring); each cell is the mean over its images.")
    text = markdown(res["cells"], tuple(res["levels"]), head)
    if md_path:
        from stereo_unc.io.atomic import atomic_write_text

        atomic_write_text(md_path, text, overwrite=overwrite)
    print(text, flush=True)


def merge(paths: list[str], json_path: str | None, md_path: str | None, overwrite: bool) -> None:
    """One result of several runs' rows; refuses runs of different weights files, calibrations or levels."""
    import json

    runs = [json.loads(Path(p).read_text()) for p in paths]
    first = runs[0]
    for r in runs[1:]:
        if (r["sha256"], r["calibration"], r["levels"]) != (first["sha256"], first["calibration"], first["levels"]):
            raise SystemExit("error: --merge needs runs of one weights file, calibration and levels")
    rows = [row for r in runs for row in r["rows"]]
    write({**first, "cells": table(rows, tuple(first["levels"])), "rows": rows, "merged": paths}, json_path,
          md_path, overwrite)


if __name__ == "__main__":
    main()
