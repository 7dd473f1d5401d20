"""The steps a model runs around its network, as its weights record declares them (no torch needed).

A :class:`Pipeline` says which optional steps a prediction runs, in this order:

1. ``photometric``: the photometric stage, a subset of :data:`PHOTOMETRIC_STEPS` run once each, in that order
   (stereo_unc.classical.photometric.prepare_pair);
2. ``range``: ``"estimate"`` - the disparity search range comes from the coarse SGBM pass when ``--max-disp`` is
   not given (stereo_unc.classical.range); ``"none"`` - the network searches its own range and no pass runs;
3. ``clamp``: outputs are kept inside the searched range [0, max_disp] (prediction._keep_in_range);
4. ``variance_bound``: the variance maps are bounded by what that range allows (prediction._bound_variance);
5. ``calibration``: the predictive distribution is rescaled by the calibration stored with the model
   (stereo_unc.mogel.rescale).

Each family has defaults (:data:`FAMILY_DEFAULTS`): the SGBM-prior hybrid runs all of them; STTR - and so an
official STTR checkpoint - runs none, so it gives the network's own answer; SGBM runs the range pass and the clamp
only. A weights record overrides them with a ``[pipeline]`` table of the same keys. The user overrides the
photometric stage with ``--photometric on|off`` (``auto``: what the record says) and gives any model a range with
``--max-disp``, which then also turns on the clamp and the variance bound (a searched range is a known bound).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

from stereo_unc.errors import OptionError, WeightsError

#: the photometric stage's steps, in the order they run
PHOTOMETRIC_STEPS = ("view_match", "exposure", "denoise")
RANGE_POLICIES = ("estimate", "none")
PHOTOMETRIC_CHOICES = ("auto", "on", "off")


@dataclass(frozen=True)
class Pipeline:
    """What runs around the network for one model (see the module docstring); ``source`` says who decided."""

    photometric: tuple[str, ...] = ()
    range: str = "none"
    clamp: bool = False
    variance_bound: bool = False
    calibration: bool = True
    source: str = "family default"

    def steps(self, max_disp_given: bool, variances: bool = True, calibrated: bool = True) -> list[str]:
        """The names of the steps that run, in order, for a call with or without ``--max-disp``; ``variances``:
        the model outputs MoG-EL variances (the bound applies to them only); ``calibrated``: it stores a
        calibration that is not the identity."""
        out = list(self.photometric)
        if self.range == "estimate" and not max_disp_given:
            out.append("range_estimate")
        if self.clamp:
            out.append("range_clamp")
        if self.variance_bound and variances:
            out.append("variance_bound")
        if self.calibration and variances and calibrated:
            out.append("calibration")
        return out

    def record(self, max_disp_given: bool, variances: bool = True, calibrated: bool = True) -> dict[str, Any]:
        """The sidecar's ``pipeline`` entry: the steps that ran (:meth:`steps`) and who declared them."""
        return {"steps": self.steps(max_disp_given, variances, calibrated), "declared_by": self.source}


FAMILY_DEFAULTS: dict[str, Pipeline] = {
    "hybrid": Pipeline(PHOTOMETRIC_STEPS, "estimate", True, True, True),
    "sttr": Pipeline((), "none", False, False, True),
    "sgbm": Pipeline((), "estimate", True, False, False),
}


def from_table(family: str, table: dict[str, Any] | None, where: str = "weights record") -> Pipeline:
    """The pipeline of a model of ``family`` whose record (or checkpoint) carries ``table`` (its ``[pipeline]``;
    None or empty: the family's defaults). Unknown keys or values are a :class:`WeightsError`."""
    if family not in FAMILY_DEFAULTS:
        raise WeightsError(f"{where}: no pipeline defaults for model family {family!r}")
    base = FAMILY_DEFAULTS[family]
    if not table:
        return base
    unknown = set(table) - {"photometric", "range", "clamp", "variance_bound", "calibration"}
    if unknown:
        raise WeightsError(f"{where}: [pipeline] has unknown keys {sorted(unknown)}")
    kw: dict[str, Any] = {}
    if "photometric" in table:
        steps = table["photometric"]
        if not isinstance(steps, list) or any(s not in PHOTOMETRIC_STEPS for s in steps):
            raise WeightsError(f"{where}: [pipeline] photometric must be a list of {', '.join(PHOTOMETRIC_STEPS)}")
        kw["photometric"] = tuple(s for s in PHOTOMETRIC_STEPS if s in steps)  # always in the stage's order
    if "range" in table:
        if table["range"] not in RANGE_POLICIES:
            raise WeightsError(f"{where}: [pipeline] range must be one of {', '.join(RANGE_POLICIES)}")
        if table["range"] == "none" and family != "sttr":
            raise WeightsError(f"{where}: [pipeline] range = \"none\": a {family} model needs a search range")
        kw["range"] = table["range"]
    for key in ("clamp", "variance_bound", "calibration"):
        if key in table:
            if not isinstance(table[key], bool):
                raise WeightsError(f"{where}: [pipeline] {key} must be true or false")
            kw[key] = table[key]
    return replace(base, source="weights record", **kw)


def for_call(pipeline: Pipeline, photometric: str | tuple[str, ...] = "auto", max_disp_given: bool = False) -> Pipeline:
    """``pipeline`` with the user's choices applied: ``photometric`` ``on`` (every step of the stage), ``off``
    (none), ``auto`` (as declared) or a tuple of step names (exactly those); a given ``--max-disp`` turns on the
    clamp and the variance bound."""
    p = pipeline
    if isinstance(photometric, tuple):
        if any(s not in PHOTOMETRIC_STEPS for s in photometric):
            raise OptionError(f"photometric steps must be among {', '.join(PHOTOMETRIC_STEPS)}, got {photometric}")
        steps = tuple(s for s in PHOTOMETRIC_STEPS if s in photometric)
        if steps != p.photometric:
            p = replace(p, photometric=steps, source=f"{p.source}, photometric steps {', '.join(steps) or 'none'}")
        photometric = "auto"
    if photometric not in PHOTOMETRIC_CHOICES:
        raise OptionError(f"--photometric must be one of {', '.join(PHOTOMETRIC_CHOICES)}, got {photometric!r}")
    if photometric == "on" and p.photometric != PHOTOMETRIC_STEPS:
        p = replace(p, photometric=PHOTOMETRIC_STEPS, source=f"{p.source}, --photometric on")
    elif photometric == "off" and p.photometric:
        p = replace(p, photometric=(), source=f"{p.source}, --photometric off")
    if max_disp_given and p.range == "none":
        p = replace(p, clamp=True, variance_bound=True, source=f"{p.source}, --max-disp")
    return p


def pipeline_for(family: str, table: dict[str, Any] | None, photometric: str | tuple[str, ...] = "auto",
                 where: str = "weights record") -> Pipeline:
    """A loaded model's pipeline: its record's (or checkpoint's) ``[pipeline]`` table over its family's defaults,
    with the user's ``photometric`` choice (:func:`for_call`)."""
    return for_call(from_table(family, table, where), photometric)


def pipeline_record(pipeline: Pipeline, max_disp: int | None, variances: bool = True,
                    calibrated: bool = True) -> dict[str, Any]:
    """The sidecar's ``pipeline`` entry of one call (``max_disp``: the user's ``--max-disp``, or None)."""
    given = max_disp is not None
    return for_call(pipeline, "auto", given).record(given, variances, calibrated)


def no_range(meta: dict[str, Any]) -> None:
    """Note in ``meta`` that no search range was set (the network searches its own); returns None, the range."""
    meta["max_disp_source"] = "none: the network's own range (its pipeline runs no range pass)"
    meta["max_disp"] = None
    return None


def is_calibrated(scale: float, power: float, tail: float, texture_power: float = 0.0) -> bool:
    """Whether a stored calibration (stereo_unc.mogel.rescale: ``scale``, ``power``, ``tail``; the per-image
    ``texture_power`` of stereo_unc.mogel_maps.image_scale) changes anything."""
    return (float(scale), float(power), float(tail), float(texture_power)) != (1.0, 0.0, 1.0, 0.0)
