"""Coverage of the half-width maps that ``predict --interval`` writes, on the shared fixtures (and real-dev scenes).

    python benchmarks/interval_coverage.py [--levels 0.68,0.95] [--split val] [--threads 2] [--json OUT [--overwrite]]

For each pair: ``Predictor.predict(..., intervals=levels)`` as ``predict --interval`` runs it (torch runtime, KITTI
at max_disp 192, Middlebury with its own range), then the fraction of GT pixels with |disparity - GT| <= q (the
interval disparity -+ q), the median half-width and the seconds the intervals took. The coverage should equal
``eval``'s predictive coverage of the same pair (both are the calibrated mixture's central intervals).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np
from realdev_eval import fixtures

from stereo_unc.cli.common import emit_json
from stereo_unc.evaluation.evaluate import metric_disparity
from stereo_unc.inference.intervals import check_levels, level_key
from stereo_unc.inference.predictor import Predictor


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--levels", default="0.68,0.95")
    ap.add_argument("--split", default=None, choices=("val", "train"), help="also these real-dev scenes")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--json", default=None)
    ap.add_argument("--overwrite", action="store_true", help="replace an existing --json file")
    a = ap.parse_args()
    if a.json and a.json != "-" and Path(a.json).exists() and not a.overwrite:
        raise SystemExit(f"error: {a.json} exists; pass --overwrite to replace it")
    levels = check_levels([float(x) for x in a.levels.split(",")])
    items: list[tuple[str, str, Any]] = fixtures()
    if a.split:
        from realdev_eval import SHARED

        from stereo_unc.training.realdev import split

        items += [(s.kind, s.name, s.load) for s in split(str(SHARED / "real-dev"))[a.split]]
    pr = Predictor("default", threads=a.threads)
    rows = []
    for kind, name, load in items:
        left, right, gt = load()
        t = time.perf_counter()
        p = pr.predict(left, right, max_disp=192 if "kitti" in kind else None, intervals=levels)
        d = metric_disparity(p)
        ok = np.isfinite(gt) & np.isfinite(d)
        err = np.abs(d - gt)[ok]
        rec: dict[str, Any] = {"kind": kind, "name": name, "seconds": round(time.perf_counter() - t, 2),
                               "interval_seconds": round(p.meta["timings_s"]["intervals"], 2)}
        for lv in levels:
            q = p.intervals[level_key(lv)][ok]
            rec[f"cov{level_key(lv)}"] = float((err <= q).mean())
            rec[f"median_q{level_key(lv)}"] = float(np.median(q))
        rows.append(rec)
        print(" ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}" for k, v in rec.items()), flush=True)
    if a.json:
        emit_json({"levels": list(levels), "rows": rows}, a.json, overwrite=a.overwrite)


if __name__ == "__main__":
    main()
