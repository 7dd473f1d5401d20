"""The default against SGBM on kinds of input the real-dev data does not hold, built from its validation scenes.

- ``grey``: both views converted to grey (luma, repeated in three channels), as KITTI 2012 and ETH3D ship them;
  KITTI at max_disp 192 and Middlebury with the coarse range, as benchmarks/realdev_eval.py scores them.
- ``tunnel:G``: the KITTI frames far darker than ``--corrupt dark:5`` (linear gain G, e.g. 0.02 or 0.01; the
  reference camera's photon noise and read noise 0.01, stable_seed("tunnel", G, scene, view)), both models with
  the automatic range, as ``stereo-unc predict`` runs them.

    python benchmarks/unseen_conditions.py [--case grey] [--case tunnel:0.02] [--root ../shared/data/real-dev]

Prints one line per scene and case (EPE of the default, of SGBM, their ratio) and the worst ratio per case.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CASES = ("grey", "tunnel:0.02", "tunnel:0.01")
READ_NOISE = 0.01


def grey(img: np.ndarray) -> np.ndarray:
    """An RGB uint8 image as grey in three equal channels."""
    return np.repeat(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)[..., None], 3, axis=2)


def tunnel(img: np.ndarray, gain: float, name: str, view: str) -> np.ndarray:
    """``img`` at linear gain ``gain`` with the reference camera's noise (stereo_unc.evaluation.corrupt.dark)."""
    from stereo_unc.evaluation.corrupt import dark, stable_seed

    return dark(img, gain, READ_NOISE, np.random.default_rng(stable_seed("tunnel", gain, name, view)))


def main() -> None:
    from realdev_eval import epe

    from stereo_unc.inference.predictor import Predictor
    from stereo_unc.training.realdev import split

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--case", action="append", default=None, help="grey or tunnel:GAIN")
    ap.add_argument("--root", default=str(ROOT.parent / "shared" / "data" / "real-dev"))
    a = ap.parse_args()
    model, sgbm = Predictor("default"), Predictor("sgbm")
    val = split(a.root)["val"]
    for case in a.case or CASES:
        kind, _, arg = case.partition(":")
        if kind not in ("grey", "tunnel"):
            raise SystemExit(f"unknown case {case!r}: grey or tunnel:GAIN")
        ratios = []
        for s in val:
            if kind == "tunnel" and s.kind != "kitti":
                continue
            left, right, gt = s.load()
            if kind == "grey":
                left, right, md = grey(left), grey(right), (192 if s.kind == "kitti" else None)
            else:
                g = float(arg)
                left, right, md = tunnel(left, g, s.name, "left"), tunnel(right, g, s.name, "right"), None
            e_m = epe(model.predict(left, right, max_disp=md), gt)
            e_s = epe(sgbm.predict(left, right, max_disp=md), gt)
            ratios.append(e_m / e_s)
            print(f"{case:12s} {s.kind:10s} {s.name:10s} default {e_m:6.3f}  sgbm {e_s:6.3f}  ratio {ratios[-1]:.2f}",
                  flush=True)
        print(f"{case}: worst ratio {max(ratios):.2f}, default better on {sum(r < 1 for r in ratios)} of "
              f"{len(ratios)}", flush=True)


if __name__ == "__main__":
    main()
