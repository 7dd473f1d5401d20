"""Per-pixel central predictive intervals of the calibrated Student-t mixture (``predict --interval``).

The maps ``aleatoric`` / ``epistemic`` are variances; with the heavy tails of the real-pair calibration
(``mogel.rescale``'s power and tail) the mean variance is far larger than the squared errors (``eval``'s
``err²/var``), so a ``d +- z sigma`` interval is not what was calibrated. What was calibrated, and what ``eval``
reports as coverage on real pairs, is the central interval of the predictive mixture itself: ``gamma -+ q``
with ``S(q) = 1 - level`` (:func:`stereo_unc.mogel.interval`). :func:`half_widths` gives ``q`` per pixel
(:func:`stereo_unc.mogel.half_width`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from stereo_unc.errors import OptionError

if TYPE_CHECKING:  # torch only where the half-widths are solved: the CLI checks levels without it (lite runtime)
    import torch

#: rows of raw head output activated and solved at a time (bounds the float64 [pixels, K] temporaries)
ROWS = 16


def level_key(level: float) -> str:
    """The name of a level in files and the sidecar: 0.68 -> "68", 0.955 -> "95.5"."""
    return f"{100.0 * float(level):g}"


def check_levels(levels: Sequence[float]) -> tuple[float, ...]:
    """The levels as given, without repeats, each strictly between 0 and 1 (else a one-line error)."""
    out: list[float] = []
    for lv in levels:
        lv = float(lv)
        if not (0.0 < lv < 1.0):
            raise OptionError(f"--interval must lie strictly between 0 and 1 (e.g. 0.68), got {lv:g}")
        if lv not in out:
            out.append(lv)
    return tuple(out)


def half_widths(raw: torch.Tensor, K: int, levels: Sequence[float], scale: float = 1.0,  # noqa: N803
                power: float = 0.0, tail: float = 1.0) -> dict[str, np.ndarray]:
    """Half-width ``q`` (px) of the central predictive interval ``gamma -+ q`` at each level, float32 [H,W].

    ``raw``: [H, W, 1 + 4K] raw head output (the layout of :func:`stereo_unc.mogel.activate`), activated and
    calibrated as the predictor does (:func:`stereo_unc.mogel.rescale` with ``scale``, ``power``, ``tail``),
    then solved by :func:`stereo_unc.mogel.half_width` (components holding at most ``mogel.PRUNE_MASS`` of a
    pixel's responsibility left out) ``ROWS`` rows at a time."""
    from stereo_unc import mogel

    h = raw.shape[0]
    out = {level_key(lv): np.empty(raw.shape[:2], np.float32) for lv in levels}
    for r0 in range(0, h, ROWS):
        params = mogel.rescale(mogel.activate(raw[r0 : r0 + ROWS].float(), K), scale, power, tail)
        for lv in levels:
            out[level_key(lv)][r0 : r0 + ROWS] = mogel.half_width(params, lv).astype(np.float32)
    return out
