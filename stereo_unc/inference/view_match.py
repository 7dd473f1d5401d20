"""Matching the right view's intensities to the left's when the two views are exposed very differently.

Why: two cameras with different gain, gamma or white balance (``--corrupt exposure``; auto-exposure rigs) break the
brightness-constancy that SGBM's and the refinement's matching costs assume. Under ``exposure:5`` on the real-dev
train scenes SGBM keeps few matches and the default's mean EPE rose from 1.67 to 11.4 px on KITTI.

Rule (chosen on the real-dev train scenes only, then fixed; see the closing note of issue 21):

- the difference between the views is the 1-D Wasserstein distance between their grey-level histograms
  (``sum |CDF_left - CDF_right|`` over the 256 levels, in grey levels: the mean shift a monotone remapping has to
  undo);
- from :data:`MIN_DIFFERENCE` grey levels on, each colour channel of the right view is remapped by the lookup table
  that carries its cumulative histogram onto the left view's (histogram specification); the left view, whose
  frame every output is in, is never changed;
- below it the pair passes bit for bit. Real pairs differ by 0.9-11.1 grey levels (all 48 real-dev scenes and both
  fixtures; Middlebury's wide baseline shows the views different content), the suite's ``exposure:3`` by 4-28,
  ``exposure:5`` by 8-65.

Choice (``python benchmarks/view_match_sweep.py``, rows in ``benchmarks/results/view_match_sweep_train.jsonl``): the
default on the 36 train scenes clean and under exposure:1/3/5 (144 rows), matching from thresholds 0-20 and never.
Matching every pair helps KITTI (clean 1.67 -> 1.57) but hurts Middlebury (clean 2.09 -> 2.42, its views differ by
content, not exposure). Rule: no (kind, corruption) cell more than 1 % worse than never matching, then the fewest
rows more than 10 % worse than SGBM: 12 grey levels (3 rows against 4; exposure:5 KITTI 11.43 -> 1.74, Middlebury
6.97 -> 2.67; no clean train pair is touched).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

#: histogram difference (grey levels) from which the right view is matched to the left
MIN_DIFFERENCE = 12.0


@dataclass(frozen=True)
class ViewMatch:
    """The views' histogram difference before (and after) matching, grey levels, and whether it was applied."""

    difference: float
    applied: bool
    after: float | None = None

    def record(self) -> dict[str, float | bool | str | None]:
        return {"applied": self.applied, "difference_grey": round(self.difference, 2),
                "after_grey": None if self.after is None else round(self.after, 2),
                "rule": f"right view's channels histogram-matched to the left's when the grey histograms differ by "
                        f">= {MIN_DIFFERENCE:g} grey levels (Wasserstein-1)"}


def _cdf(channel: np.ndarray) -> np.ndarray:
    return np.bincount(channel.ravel(), minlength=256).cumsum() / channel.size


def _grey(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img


def histogram_difference(left: np.ndarray, right: np.ndarray) -> float:
    """Wasserstein-1 distance between the two uint8 views' grey-level histograms, in grey levels."""
    return float(np.abs(_cdf(_grey(left)) - _cdf(_grey(right))).sum())


def match_to(src: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """``src`` (uint8, H x W x C or H x W) with each channel remapped so that its histogram follows ``ref``'s: the
    lookup table sends a level of cumulative share p to the first level of ``ref`` whose cumulative share is >= p."""
    if src.ndim == 2:
        return match_to(src[..., None], ref[..., None])[..., 0]
    out = np.empty_like(src)
    for c in range(src.shape[2]):
        lut = np.clip(np.searchsorted(_cdf(ref[..., c]), _cdf(src[..., c]), side="left"), 0, 255).astype(np.uint8)
        out[..., c] = lut[src[..., c]]
    return out


def match_views(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, ViewMatch]:
    """The right view matched to the left (the rule of the module docstring), or itself, and what was decided."""
    diff = histogram_difference(left, right)
    if diff < MIN_DIFFERENCE:
        return right, ViewMatch(diff, False)
    matched = match_to(right, left)
    return matched, ViewMatch(diff, True, histogram_difference(left, matched))
