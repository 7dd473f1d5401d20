"""The options of one ``stereo-unc predict`` call (stereo_unc.inference.run.predict_pairs)."""

from __future__ import annotations

import shlex
import sys
from dataclasses import dataclass, field
from pathlib import Path

from stereo_unc.io.calib import Calib


@dataclass
class PredictOptions:
    out_dir: Path
    max_disp: int | None = None
    scale: float = 1.0
    formats: tuple[str, ...] = ()
    mask_occluded: bool = False
    confidence_density: float | None = None
    calib: Calib | None = None
    focal: float | None = None
    baseline_m: float | None = None
    doffs: float = 0.0
    overwrite: bool = False
    skip_existing: bool = False
    fail_fast: bool = False
    max_memory_gb: float | None = None  # None: $STEREO_UNC_MAX_MEMORY_GB, else min(4 GB, available now)
    tile: int | None = None  # force tiling in bands of this many rows
    batch: int = 1  # pairs per network pass (same-size pairs only)
    intervals: tuple[float, ...] = ()  # levels of the central predictive intervals to write (torch runtime)
    command: str = field(default_factory=lambda: " ".join(shlex.quote(a) for a in sys.argv))
    #: once-per-process seconds put first in every pair's ``timings_s`` (the CLI's: ``startup``, from the process
    #: start to the command, ``imports`` of the inference stack, ``load`` of the weights)
    process_timings: dict[str, float] | None = None
