"""The README's "Reading the uncertainty" figure: the panel that ``stereo-unc predict`` writes for a real pair with
GT (scikit-image's Middlebury Motorcycle, bundled), with the measured coverage of its 68 % and 95 % predictive
intervals printed under it.

    python benchmarks/reading_figure.py --out docs/panel.png --overwrite

Runs the real command (``stereo-unc predict --interval 0.68 --interval 0.95``, the default weights) in a child
process, reads the written disparity and interval half-widths, and counts the GT pixels with |d - d_true| <= q.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np


def coverage(disp: np.ndarray, gt: np.ndarray, half: np.ndarray) -> float:
    """% of GT pixels (finite, > 0) whose error is within the interval half-width."""
    ok = np.isfinite(gt) & (gt > 0) & np.isfinite(disp) & np.isfinite(half)
    return float(100.0 * (np.abs(disp[ok] - gt[ok]) <= half[ok]).mean())


def caption(panel: np.ndarray, lines: list[str]) -> np.ndarray:
    """``panel`` (uint8 RGB) with ``lines`` of text in a strip under it."""
    w = panel.shape[1]
    fs = max(0.5, w / 1600.0)
    th = max(1, int(round(fs * 1.6)))
    (_, text_h), base = cv2.getTextSize("Ag", cv2.FONT_HERSHEY_SIMPLEX, fs, th)
    step = text_h + base + int(text_h * 0.6)
    strip = np.full((step * len(lines) + text_h, w, 3), 18, np.uint8)
    for i, line in enumerate(lines):
        cv2.putText(strip, line, (int(text_h * 0.8), step * (i + 1)), cv2.FONT_HERSHEY_SIMPLEX, fs, (235, 235, 235),
                    th, cv2.LINE_AA)
    return np.concatenate([panel, strip], 0)


def main(argv: list[str] | None = None) -> None:
    from stereo_unc.data.samples import motorcycle
    from stereo_unc.io.images import read_image, write_png
    from stereo_unc.io.pfm import read_pfm

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--weights", default="default")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    a = ap.parse_args(argv)
    if a.out.exists() and not a.overwrite:
        raise SystemExit(f"error: {a.out} exists; pass --overwrite to replace it")
    left, right, gt = motorcycle(with_gt=True)
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        write_png(d / "motorcycle.png", left)
        write_png(d / "motorcycle_right.png", right)
        cmd = [sys.executable, "-m", "stereo_unc", "predict", str(d / "motorcycle.png"),
               str(d / "motorcycle_right.png"), "-o", str(d / "out"), "--weights", a.weights,
               "--interval", "0.68", "--interval", "0.95"]
        subprocess.run(cmd, check=True)
        out = d / "out"
        disp = read_pfm(out / "motorcycle_disp.pfm")
        import tifffile

        cov = {lv: coverage(disp, gt, tifffile.imread(out / f"motorcycle_halfwidth{lv}.tiff")) for lv in ("68", "95")}
        panel = read_image(out / "motorcycle_panel.png")
        side = json.loads((out / "motorcycle.json").read_text())
    err = np.abs(disp - gt)[np.isfinite(gt) & (gt > 0)]
    lines = [f"Middlebury Motorcycle (scikit-image, 741x500), weights {side['weights']['name']}: "
             f"EPE {err.mean():.2f} px, bad-3 {100 * (err > 3).mean():.1f} %",
             f"68 % intervals cover {cov['68']:.1f} % of the GT pixels, 95 % intervals cover {cov['95']:.1f} %"]
    write_png(a.out, caption(panel, lines), overwrite=a.overwrite)
    print(json.dumps({"coverage": cov, "epe": float(err.mean()), "out": str(a.out)}))


if __name__ == "__main__":
    main()
