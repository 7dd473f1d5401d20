"""Records beside a weights file: ``my-camera.pt`` + ``my-camera.toml`` (what ``stereo-unc adapt`` writes).

The record has the fields of a ``weights_spec/*.toml`` record (stereo_unc.weights.WeightsRecord); its ``file`` is
the weights file's name, looked up beside the record. :func:`sidecar_record` lets ``weights show my-camera.pt``
read it, and :func:`check_sidecar` makes loading ``--weights my-camera.pt`` refuse a file whose sha256 differs
from its record's. A record and its file can also be moved into ``weights_spec/`` and ``weights/`` as they are.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from stereo_unc.errors import WeightsError

_BARE = re.compile(r"^[A-Za-z0-9_-]+$")


def sidecar_path(weights: Path) -> Path:
    """The record of weights file ``weights``: the same name with ``.toml``."""
    return Path(weights).with_suffix(".toml")


def _local_class() -> type:
    from stereo_unc.weights import WeightsRecord

    @dataclass(frozen=True)
    class SidecarRecord(WeightsRecord):
        """A weights record read from beside its weights file."""

        where: str = ""

        @property
        def installed_path(self) -> Path | None:
            p = Path(self.where)
            return p if p.is_file() else None

        @property
        def location(self) -> str:
            return "beside its record" if self.installed_path is not None else "not installed"

    return SidecarRecord


def sidecar_record(spec: str) -> Any | None:
    """The record beside weights file ``spec`` (a path to a ``.pt`` with a ``.toml`` of the same name, or the
    ``.toml`` itself), or None when ``spec`` is not such a path."""
    from stereo_unc.weights import _parse_record

    p = Path(spec)
    if p.suffix == ".toml":
        rec_path = p
    elif p.suffix == ".pt":
        rec_path = sidecar_path(p)
    else:
        return None
    if not rec_path.is_file():
        return None
    rec = _parse_record(rec_path)
    fields = {k: getattr(rec, k) for k in rec.__dataclass_fields__}
    return _local_class()(**fields, where=str(rec_path.with_name(rec.file)))


def check_sidecar(weights: Path, digest: str) -> None:
    """Refuse weights whose record beside them names another sha256 (a file replaced or damaged)."""
    rec_path = sidecar_path(weights)
    if weights.suffix != ".pt" or not rec_path.is_file():
        return
    from stereo_unc.weights import _parse_record

    rec = _parse_record(rec_path)
    if rec.file == weights.name and rec.sha256 and rec.sha256 != digest:
        raise WeightsError(f"weights file {weights} does not match the sha256 of its record {rec_path} (expected "
                           f"{rec.sha256[:12]}..., got {digest[:12]}...): refusing to load it")


# ------------------------------------------------------------------------------------------- writing TOML


def _key(k: str) -> str:
    return k if _BARE.match(k) else json.dumps(k)


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # JSON string escapes are valid TOML basic-string escapes
    if v is None:
        return '"none"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_key(str(k))} = {_value(x)}" for k, x in v.items()) + " }"
    if hasattr(v, "item"):  # numpy scalars
        return _value(v.item())
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dumps(d: dict[str, Any]) -> str:
    """``d`` as TOML: its scalars and lists first, then one ``[table]`` per dict value (nested dicts inline)."""
    lines = [f"{_key(k)} = {_value(v)}" for k, v in d.items() if not isinstance(v, dict)]
    for k, v in d.items():
        if isinstance(v, dict):
            lines += ["", f"[{_key(k)}]"] + [f"{_key(str(a))} = {_value(b)}" for a, b in v.items()]
    return "\n".join(lines) + "\n"


def write_record(path: Path, record: dict[str, Any]) -> None:
    """Write ``record`` as TOML to ``path`` (atomically), after checking it reads back as a weights record."""
    import tomllib

    from stereo_unc.io.atomic import atomic_write_text

    text = dumps(record)
    tomllib.loads(text)
    atomic_write_text(path, text, overwrite=True)
    from stereo_unc.weights import _parse_record

    _parse_record(path)


def adapted_record(out: Path, digest: str, base: Any, model: Any, report: dict[str, Any]) -> dict[str, Any]:
    """The record of adapted weights ``out`` (sha256 ``digest``) made from loaded base weights ``base`` (with
    ``model``): the base record's licence and pipeline, the adapted config, and the held-out report; the base's
    ``[novelty]`` table (stereo_unc.novelty) where the adapted weights keep its refinement ensemble."""
    from stereo_unc.io.checkpoint import load_safely
    from stereo_unc.weights import get_record

    try:
        brec = get_record(base.source)
        licence, pipeline, base_name = brec.licence, brec.data.get("pipeline"), brec.name
        novelty = brec.data.get("novelty")
    except WeightsError:
        licence, pipeline, base_name, novelty = "same as the base weights", None, base.source, None
    cfg = {k: v for k, v in load_safely(out)["model_config"].items() if v is not None}
    b, a = report["base"]["summary"], report["adapted"]["summary"]
    selfsup = report.get("mode") == "self-supervised"
    refined = bool((report.get("refine") or {}).get("best_step"))
    what = ("its cue head refit without GT (photometric; the base calibration kept)" if selfsup else
            "its refinement U-Net fine-tuned, its cue head and calibration refit with GT" if refined else
            "its cue head and calibration refit with GT")
    rec: dict[str, Any] = {
        "name": out.stem, "kind": "network", "default": False,
        "description": (f"{base_name} with {what} on the user's pairs by stereo-unc "
                        f"adapt ({len(report['split']['fit'])} fit, {len(report['split']['select'])} select, "
                        f"{len(report['held_out'])} held out). {report['verdict']}."),
        "licence": licence, "architecture": "hybrid-sgbm", "file": out.name, "sha256": digest,
        "size_bytes": out.stat().st_size, "params": sum(p.numel() for p in model.parameters()),
        "config": cfg,
        "adapt": {"base": base_name, "base_sha256": base.sha256, "mode": report.get("mode", "gt"),
                  "split_rule": report["split"]["rule"],
                  "fit_pairs": report["split"]["fit"], "select_pairs": report["split"]["select"],
                  "held_out": report["held_out"], "seed": report["seed"], "steps": report["fit"]["steps"],
                  "best_step": report["fit"]["best_step"], "fit_minutes": report["fit"]["fit_minutes"],
                  "calibration": {k: report["calibration"][k] for k in ("scale", "power", "tail")},
                  **({"refine_steps": report["refine"]["steps"], "refine_best_step": report["refine"]["best_step"],
                      "refine_minutes": report["refine"]["fit_minutes"]} if report.get("refine") else {}),
                  "source": report.get("source", {})},
        "report": {"pairs": "held-out pairs (never fitted, selected or calibrated on)", "base": b, "adapted": a,
                   "better": report["better"]},
    }
    if pipeline is not None:
        rec["pipeline"] = pipeline
    if novelty is not None and cfg.get("members"):  # the base's members, not refit: what they saw is unchanged
        rec["novelty"] = novelty
    return rec
