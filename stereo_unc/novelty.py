"""How unlike its training images an input is: a per-image novelty that moves part of the total to the epistemic map.

The refinement ensemble's disagreement (stereo_unc.mogel_maps.ensemble_split) is measured between copies of one
network fine-tuned on the same kind of images; on input of a kind none of them saw (a mono camera's grey frames,
colours or exposures outside the training set) they can agree and all be unsure. The novelty term says how far an
image lies outside its weights' training images in a few global statistics of the working left view, computed on
a 4x area-downsampled copy so sensor noise hardly moves them (noise is aleatoric: it must not read as novelty):

* ``colourfulness``: Hasler and Suesstrunk's M = sqrt(var(rg) + var(yb)) + 0.3 sqrt(mean(rg)^2 + mean(yb)^2),
  rg = R - G, yb = (R + G) / 2 - B (grey levels; 0 for a grey image);
* ``luma_mean`` and ``luma_contrast``: the mean and the standard deviation of the luma (ITU-R 601 weights).

Each statistic ``f`` is read as ``u = log(max(f, 1))``. A weights record may carry a ``[novelty]`` table (written by
python -m stereo_unc.training.novelty_fit from the images the ensemble was fitted on; an adapted record that keeps
the base's members keeps its table):

    [novelty]
    features = ["colourfulness", "luma_mean", "luma_contrast"]
    low = [...]     # per feature: the smallest u over the reference images
    high = [...]    # the largest
    spread = [...]  # the standard deviation of u over them (at least SPREAD_FLOOR)

The image's distance is ``d = sqrt(sum_i z_i^2)``, ``z_i = max(0, max(low_i - u_i, u_i - high_i) / spread_i -
MARGIN)``: 0 inside the reference's range and within MARGIN spreads of it (the range is that of a sample of a few
dozen scenes, narrower than what they stand for; chosen on the validation split, where one clean KITTI frame lies
0.013 spreads above the training frames' contrast). Its novelty is ``n = NOVELTY_MAX (1 - exp(-d))``.
ensemble_split then moves the fraction ``n`` of what the members agree on to the epistemic map: ``epistemic = e +
n (V - e)``, ``aleatoric = (1 - n) (V - e)`` (``e`` the ensemble's variance, ``V`` the total). The total, its
ranking and the intervals are unchanged. ``NOVELTY_MAX`` = 1/2 is a fixed rule, not fitted: on an input of a new
kind at most half of the agreed spread is called reducible, so the aleatoric map keeps its picture (occlusions,
borders, flat regions) at half its size.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from stereo_unc.errors import WeightsError

#: the statistics, in the order of a reference's arrays
FEATURES: tuple[str, ...] = ("colourfulness", "luma_mean", "luma_contrast")
#: the statistics are computed on the image area-downsampled by this factor
DOWNSAMPLE = 4
#: statistics below this (grey levels) count as this much before the log
STAT_FLOOR = 1.0
#: the smallest spread (in log units) a reference may divide by
SPREAD_FLOOR = 0.05
#: the largest fraction of the agreed variance moved to the epistemic map
NOVELTY_MAX = 0.5
#: how far outside the reference's range (in spreads) an image still counts as inside it
MARGIN = 0.5


def image_statistics(img: np.ndarray) -> dict[str, float]:
    """The :data:`FEATURES` of a uint8 image, RGB [H,W,3] or grey [H,W] (module docstring), in grey levels."""
    import cv2

    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    if img.ndim != 3 or img.shape[2] != 3 or img.shape[0] < 1 or img.shape[1] < 1:
        raise ValueError(f"image_statistics: expected an [H,W,3] or [H,W] image, got {img.shape}")
    h, w = img.shape[:2]
    small = cv2.resize(np.ascontiguousarray(img), (max(1, w // DOWNSAMPLE), max(1, h // DOWNSAMPLE)),
                       interpolation=cv2.INTER_AREA).astype(np.float64)
    r, g, b = small[..., 0], small[..., 1], small[..., 2]
    rg, yb = r - g, 0.5 * (r + g) - b
    colour = math.sqrt(rg.var() + yb.var()) + 0.3 * math.sqrt(rg.mean() ** 2 + yb.mean() ** 2)
    luma = 0.299 * r + 0.587 * g + 0.114 * b
    return {"colourfulness": float(colour), "luma_mean": float(luma.mean()), "luma_contrast": float(luma.std())}


def log_statistics(stats: dict[str, float]) -> np.ndarray:
    """``log(max(f, STAT_FLOOR))`` of each of :data:`FEATURES` in ``stats`` (float64 [F])."""
    return np.array([math.log(max(float(stats[f]), STAT_FLOOR)) for f in FEATURES])


@dataclass(frozen=True)
class NoveltyReference:
    """A ``[novelty]`` table: per feature of :data:`FEATURES` the range ``low`` .. ``high`` of the reference
    images' log statistics and their ``spread``; ``images``: how many images it was made from (0 = not said)."""

    low: tuple[float, ...]
    high: tuple[float, ...]
    spread: tuple[float, ...]
    images: int = 0

    @classmethod
    def fit(cls, stats: Sequence[dict[str, float]]) -> NoveltyReference:
        """The reference of images with these :func:`image_statistics` (at least 2)."""
        if len(stats) < 2:
            raise ValueError("a novelty reference needs the statistics of at least 2 images")
        u = np.stack([log_statistics(s) for s in stats])
        return cls(tuple(float(v) for v in u.min(0)), tuple(float(v) for v in u.max(0)),
                   tuple(float(max(v, SPREAD_FLOOR)) for v in u.std(0)), len(stats))

    @classmethod
    def from_table(cls, table: Any, where: str) -> NoveltyReference:
        """A checked ``[novelty]`` table (a WeightsError naming ``where`` otherwise)."""
        if not isinstance(table, dict):
            raise WeightsError(f"{where}: [novelty] must be a table")
        if list(table.get("features") or []) != list(FEATURES):
            raise WeightsError(f"{where}: [novelty] features must be {list(FEATURES)}")
        arrays = {}
        for key in ("low", "high", "spread"):
            v = table.get(key)
            if not isinstance(v, list) or len(v) != len(FEATURES) or not all(
                    isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v):
                raise WeightsError(f"{where}: [novelty] {key} must be {len(FEATURES)} finite numbers")
            arrays[key] = tuple(float(x) for x in v)
        if any(lo > hi for lo, hi in zip(arrays["low"], arrays["high"], strict=True)):
            raise WeightsError(f"{where}: [novelty] low must not exceed high")
        if any(s < SPREAD_FLOOR for s in arrays["spread"]):
            raise WeightsError(f"{where}: [novelty] spread must be >= {SPREAD_FLOOR}")
        images = table.get("images", 0)
        if not isinstance(images, int) or isinstance(images, bool) or images < 0:
            raise WeightsError(f"{where}: [novelty] images must be a count")
        return cls(arrays["low"], arrays["high"], arrays["spread"], images)

    def to_table(self) -> dict[str, Any]:
        """The ``[novelty]`` table of this reference."""
        return {"features": list(FEATURES), "low": [round(v, 6) for v in self.low],
                "high": [round(v, 6) for v in self.high], "spread": [round(v, 6) for v in self.spread],
                "images": self.images}

    def excess(self, stats: dict[str, float]) -> np.ndarray:
        """Per feature, how far the image's log statistic lies outside the range, in spreads, less :data:`MARGIN`
        (0 inside the range and within the margin)."""
        u = log_statistics(stats)
        lo, hi, s = np.array(self.low), np.array(self.high), np.array(self.spread)
        return np.maximum(0.0, np.maximum(lo - u, u - hi) / s - MARGIN)


def novelty_of(distance: float) -> float:
    """``NOVELTY_MAX (1 - exp(-d))`` of a distance ``d >= 0`` (module docstring)."""
    if not (distance >= 0.0):
        raise ValueError(f"novelty_of: distance must be >= 0, got {distance}")
    return NOVELTY_MAX * (1.0 - math.exp(-float(distance)))


def image_novelty(img: np.ndarray, ref: NoveltyReference) -> dict[str, Any]:
    """The novelty of a uint8 image against ``ref``: ``novelty`` (0 .. NOVELTY_MAX), ``distance`` (spreads),
    ``outside`` (the features outside the range) and ``statistics`` (grey levels), as the sidecar reports them."""
    stats = image_statistics(img)
    z = ref.excess(stats)
    d = float(np.sqrt((z * z).sum()))
    return {"novelty": round(novelty_of(d), 6), "distance": round(d, 4),
            "outside": [f for f, v in zip(FEATURES, z, strict=True) if v > 0],
            "statistics": {f: round(v, 3) for f, v in stats.items()}}


_CACHE: dict[tuple[str, str], NoveltyReference | None] = {}


def reference_for(described: dict[str, Any], record: Any = None) -> NoveltyReference | None:
    """The ``[novelty]`` table of the weights record of a predictor's ``describe()``: ``record`` (the predictor's
    own, where it has one), a registered record with its sha256, else the record beside a weights file given by
    path (stereo_unc.record_sidecar); None when there is none."""
    from stereo_unc.weights import records

    sha, source = str(described.get("sha256") or ""), str(described.get("weights") or "")
    if not sha:
        return None
    if (sha, source) not in _CACHE:  # by source too: the same file may gain a record beside it (adapt writes one)
        found = None
        recs = ([record] if record is not None else []) + list(records().values())
        if source.endswith(".pt"):
            from stereo_unc.record_sidecar import sidecar_record

            local = sidecar_record(source)
            recs = ([local] if local is not None else []) + recs
        for rec in recs:
            if rec.sha256 == sha and "novelty" in rec.data:
                found = NoveltyReference.from_table(rec.data["novelty"], f"weights record {rec.name}")
                break
        _CACHE[(sha, source)] = found
    return _CACHE[(sha, source)]


def ensemble_reference(described: dict[str, Any], members: int, record: Any = None) -> NoveltyReference | None:
    """The reference a predictor splits with: its record's (:func:`reference_for`) when its model has a
    refinement ensemble (``members`` > 0; the novelty term only moves part of the ensemble split), else None."""
    return reference_for(described, record) if members > 0 else None


def novelty_value(found: dict[str, Any] | None) -> float:
    """The ``novelty`` of an :func:`image_novelty` result, 0 for None (no reference)."""
    return float(found["novelty"]) if found else 0.0
