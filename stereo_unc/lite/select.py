"""Which runtime a caller gets (no torch imported here): the one rule of ``predict``, the Python API, ``eval`` and
``profile`` (:func:`open_predictor`), and ``--runtime auto|torch|lite``.

``auto`` takes the lite runtime (stereo_unc.lite) when the weights name a record with a ``[lite]`` table whose model
it implements and whose graph files are installed, on ``--device cpu``, without ``--amp`` and without ``--batch`` > 1
(the lite runtime runs pairs one at a time), and (:func:`lite_would_tile`) when no pair needs tiling under the lite
runtime's memory estimate; else the torch predictor. ``lite`` refuses with one line where auto
would not take it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from stereo_unc.errors import OptionError, WeightsError

RUNTIMES = ("auto", "torch", "lite")


def lite_obstacle(weights: str, device: str = "cpu", amp: bool = False, batch: int = 1) -> str | None:
    """Why the lite runtime cannot run these options (one phrase), or None when it can. Reads the weights records
    and checks the graph files exist (their sha256 is checked when they are loaded)."""
    from stereo_unc.cue_hybrid import UnsupportedModelError, check_supported
    from stereo_unc.lite.graphs import graph_path, lite_spec
    from stereo_unc.weights import get_record

    if device != "cpu":
        return f"it runs on the CPU only (--device {device})"
    if amp:
        return "it has no mixed precision (--amp)"
    if batch > 1:
        return "it runs pairs one at a time (--batch > 1)"
    try:
        rec = get_record(weights)
    except WeightsError:
        return f"--weights {weights!r} is not a weights record with lite graphs (a checkpoint file or unknown name)"
    try:
        spec = lite_spec(rec) if rec.kind == "network" else None
    except WeightsError as e:
        return str(e)
    if spec is None:
        return f"weights {rec.name!r} have no lite graphs (no [lite] table in their record)"
    try:
        check_supported(spec.config)
    except UnsupportedModelError as e:
        return f"the lite runtime does not implement this model ({e})"
    missing = [g.file for g in spec.graphs.values() if graph_path(g, rec) is None]
    if missing:
        return f"the lite graph {missing[0]} of {rec.name!r} is not installed"
    return None


def choose_runtime(runtime: str, weights: str, device: str = "cpu", amp: bool = False, batch: int = 1) -> str:
    """``"lite"`` or ``"torch"`` for ``--runtime`` and the other options (see the module docstring)."""
    if runtime not in RUNTIMES:
        raise OptionError(f"--runtime must be one of {', '.join(RUNTIMES)}, got {runtime!r}")
    if runtime == "torch":
        return "torch"
    why = lite_obstacle(weights, device, amp, batch if runtime == "auto" else 1)
    if why is None:
        return "lite"
    if runtime == "lite":
        raise OptionError(f"--runtime lite: {why} (use --runtime torch or auto)")
    return "torch"


def lite_would_tile(predictor: Any, lefts: list[Path], opts: Any) -> bool:
    """Whether any of these left images would be run in row bands by the lite ``predictor`` under ``opts``' memory
    budget (stereo_unc.inference.memory_plan.check_memory, from the headers only), or not fit at all.
    ``predict --runtime auto`` then takes torch: lite needs ~2.2 KB per pixel against torch's 0.9, so its bands are
    smaller and pay more overlap, and they may get less context than the model's overlap (2964x1988 at 4 GB: 16
    bands of 128 rows with 144 rows of overlap, 63 s, against torch's 4 bands of 512 rows with 192, 35 s). Import
    time does not matter at that size."""
    from stereo_unc.errors import ResourceError
    from stereo_unc.inference.memory_plan import check_memory

    for left in lefts:
        try:
            if check_memory(predictor, Path(left), opts) is not None:
                return True
        except ResourceError:
            return True
    return False


def open_predictor(weights: str = "default", runtime: str = "auto", device: str = "cpu", amp: bool = False,
                   batch: int = 1, needs_params: bool = False, lefts: list[Path] | None = None, opts: Any = None,
                   chosen: str | None = None, **kwargs: Any) -> Any:
    """The predictor for ``weights`` under the one runtime rule every caller uses (``predict``, the Python API,
    ``eval``, ``profile``): :func:`choose_runtime`, then torch wherever the lite runtime cannot serve the call -
    ``needs_params`` (the MoG-EL parameters or predictive intervals: NLL, ``--interval``), or, with
    ``runtime="auto"``, any of ``lefts`` that would be tiled under ``opts``' memory budget (:func:`lite_would_tile`).
    ``chosen``: the result of an earlier :func:`choose_runtime` call with the same options (the CLI decides before
    it imports torch). ``kwargs`` go to the predictor (threads, downsample, photometric)."""
    if chosen is None:
        chosen = choose_runtime(runtime, weights, device=device, amp=amp, batch=batch)
    if chosen == "lite" and needs_params:
        if runtime == "lite":
            raise OptionError("--runtime lite: the MoG-EL parameters and predictive intervals need the torch runtime "
                              "(use --runtime torch or auto)")
        chosen = "torch"
    if chosen == "lite":
        from stereo_unc.lite.predictor import LitePredictor

        lite = LitePredictor(weights, device=device, amp=amp, **kwargs)
        if not (runtime == "auto" and lefts and opts is not None and lite_would_tile(lite, lefts, opts)):
            return lite
    from stereo_unc.inference.predictor import Predictor

    return Predictor(weights, device=device, amp=amp, **kwargs)
