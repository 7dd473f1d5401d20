"""The arguments of the MoG-EL calibration (stereo_unc.mogel.rescale), checked once for both runtimes (no torch).

The torch maths (stereo_unc.mogel) and the torch-free runtime (stereo_unc.lite) both refuse the same bad
calibrations with the same one-line :class:`~stereo_unc.errors.OptionError`; the lite runtime cannot import mogel,
which imports torch, so the check lives here, below both.
"""

from __future__ import annotations

import math

from stereo_unc.errors import OptionError

__all__ = ["check_calibration", "check_texture_power"]

#: the largest |texture power| a calibration may carry (stereo_unc.mogel_maps.image_scale)
TEXTURE_POWER_MAX = 2.0


def check_calibration(scale: float, power: float, tail: float = 1.0) -> None:
    """A positive finite ``scale``, a finite ``power`` > -1/2 and a positive finite ``tail`` factor; anything else
    is an :class:`OptionError`."""
    if not (scale > 0 and math.isfinite(scale)):
        raise OptionError(f"calibration scale must be a positive finite number, got {scale}")
    if not (math.isfinite(power) and power > -0.5):
        raise OptionError(f"calibration power must be a finite number > -0.5, got {power}")
    if not (tail > 0 and math.isfinite(tail)):
        raise OptionError(f"calibration tail must be a positive finite number, got {tail}")


def check_texture_power(texture_power: float) -> None:
    """A finite texture power of magnitude at most :data:`TEXTURE_POWER_MAX`; anything else is an
    :class:`OptionError`."""
    if not (math.isfinite(texture_power) and abs(texture_power) <= TEXTURE_POWER_MAX):
        raise OptionError(f"calibration texture power must be a finite number in [-{TEXTURE_POWER_MAX:g}, "
                          f"{TEXTURE_POWER_MAX:g}], got {texture_power}")
