"""The photometric steps every network predictor runs on a pair before its range pass, in one place.

1. the right view's intensities tone-mapped onto the left's at corresponding points, on every pair that has enough
   of them (stereo_unc.inference.view_match);
2. the exposure gain of under-exposed pairs (stereo_unc.inference.exposure);
3. edge-preserving smoothing of very noisy pairs, on the gained views (stereo_unc.inference.denoise).

Steps 2 and 3 leave a normally exposed, normally noisy pair bit for bit as it is. SGBM, the plain comparator, never
runs them. Training on real pairs (stereo_unc.training.data) and the early classical steps
(stereo_unc.inference.early) call the same function, so they see what the predictor sees.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from stereo_unc.inference.denoise import denoise_pair
from stereo_unc.inference.exposure import normalise_exposure
from stereo_unc.inference.view_match import match_views


def prepare_pair(left: np.ndarray, right: np.ndarray, meta: dict[str, Any] | None = None, *,
                 view_match: bool = True, exposure: bool = True,
                 denoise: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The uint8 RGB pair after the steps of the module docstring that are switched on; each step that ran
    writes its record to ``meta`` (``meta["view_match"]``, ``meta["exposure"]``, ``meta["denoise"]``) when
    ``meta`` is given."""
    if view_match:
        right, m = match_views(left, right)
        if meta is not None:
            meta["view_match"] = m.record()
    if exposure:
        left, right, g = normalise_exposure(left, right)
        if meta is not None:
            meta["exposure"] = g.record()
    if denoise:
        left, right, d = denoise_pair(left, right)
        if meta is not None:
            meta["denoise"] = d.record()
    return left, right
