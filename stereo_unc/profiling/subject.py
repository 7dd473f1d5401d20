"""What is profiled: the predictor (trained weights or an untrained registry architecture, with or without
MoG-EL heads) and the input pair (two files, arrays, or a synthetic pair of a given size)."""

from __future__ import annotations

import io
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from stereo_unc.errors import OptionError, WeightsError
from stereo_unc.profiling.stages import NoMoGHead

#: the synthetic input's description in a record's ``input.source``
SYNTHETIC_SOURCE = "synthetic (blurred noise, shift W/16)"


# ------------------------------------------------------------------------------------------------- inputs


def parse_size(text: str) -> tuple[int, int]:
    """``'HxW'`` -> (H, W)."""
    parts = text.lower().replace(" ", "").split("x")
    if len(parts) != 2 or not all(p.isdigit() for p in parts):
        raise OptionError(f"--size must be HxW (e.g. 384x1248), got {text!r}")
    h, w = int(parts[0]), int(parts[1])
    if h < 32 or w < 32:
        raise OptionError(f"--size {text}: both sides must be at least 32 pixels")
    return h, w


def synthetic_pair(height: int, width: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A textured rectified pair (blurred noise; the right view is the left shifted by W/16 px).

    The networks' cost does not depend on the content; SGBM's hardly does.
    """
    import cv2

    rng = np.random.default_rng(seed)
    shift = max(1, width // 16)
    big = rng.integers(0, 256, (height, width + shift, 3), dtype=np.uint8)
    big = cv2.GaussianBlur(big, (0, 0), 1.2)
    left = np.ascontiguousarray(big[:, shift:])
    right = np.ascontiguousarray(big[:, :width])
    return left, right


def synthetic_max_disp(width: int) -> int:
    """Disparity range used for synthetic input: 192 px, at most half the width (SGBM needs range < width)."""
    return min(192, max(16, width // 2))


def search_range(width: int, max_disp: int) -> int:
    """The disparity range Predictor.predict uses for ``max_disp`` at scale 1."""
    from stereo_unc.classical.sgbm import num_disparities

    return min(num_disparities(max_disp), max(16, (width // 16) * 16))


def inputs(size: tuple[int, int] | None, pair: tuple[str, str] | None,
           pair_arrays: tuple[np.ndarray, np.ndarray] | None) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """(left, right, input info) from arrays, two image files, or a synthetic pair of ``size`` (default
    384x1248)."""
    if pair_arrays is not None:
        return pair_arrays[0], pair_arrays[1], {"source": "arrays"}
    if pair is not None:
        from stereo_unc.io.images import read_pair

        left, right = read_pair(pair[0], pair[1])
        return left, right, {"source": "pair", "left": str(pair[0]), "right": str(pair[1])}
    h, w = size or (384, 1248)
    left, right = synthetic_pair(h, w)
    return left, right, {"source": SYNTHETIC_SOURCE}


# ----------------------------------------------------------------------------------------------- models


def strip_heads(predictor: Any) -> None:
    """Remove the MoG-EL heads from a loaded predictor's model in place (the baseline of --compare-mog).

    STTR: ``mog_head = None`` (plain STTR, the transformer then keeps no features). Hybrid: the MoG head is
    replaced by :class:`~stereo_unc.profiling.stages.NoMoGHead` and any full-resolution
    uncertainty branch removed (the upsampling of its one zero channel is the only cost left); a cue head (its
    MoG-EL outputs and blend) and a refinement ensemble (the epistemic split) go too, so the disparity is the
    refinement's answer, run by the torch forward.
    """
    model = predictor.model
    if model is None:
        return
    if predictor.family == "sttr":
        model.mog_head = None
    else:
        model.refine.mog_head = NoMoGHead()
        model.head = None  # the full-resolution uncertainty branch (HybridConfig.head_full), if any
        model.unc = None  # the uncertainty U-Net (HybridConfig.unc_branch), if any
        if getattr(model, "cue", None) is not None:
            model.cue = None
            model.members = None
            model.cfg = replace(model.cfg, cue_head=False, cue_blend=False, members=0)
    predictor.K = None


def _hybrid_registry_name(prior: str) -> str:
    from stereo_unc.models.registry import get_entry, list_models

    for name in list_models():
        e = get_entry(name)
        if e.family == "hybrid" and getattr(e.default_config, "prior", None) == prior:
            return name
    raise WeightsError(f"no registered hybrid architecture with prior {prior!r}")


def _save_untrained(family: str, cfg: Any, k: int | None, path: Path) -> str:
    """Write a freshly initialised model of (family, cfg, heads k) as a checkpoint the predictor loads.

    Returns the model's registry name. Hybrid models have heads always (k None -> K = 1, stripped later).
    """
    from stereo_unc.io.checkpoint import FORMAT

    if family == "hybrid":
        from stereo_unc.models.hybrid import HybridStereo

        cfg = replace(cfg, K=k or 1)
        name = _hybrid_registry_name(cfg.prior)
        model: nn.Module = HybridStereo(cfg)
        obj: dict[str, Any] = {"format": FORMAT, "model_name": name, "model_config": cfg.to_dict(),
                               "state_dict": model.state_dict()}
    else:
        from stereo_unc.models.sttr import build_sttr

        name = cfg.name
        model = build_sttr(cfg, k)
        obj = {"state_dict": model.state_dict()}
    torch.save(obj, path)
    return name


def arch_config(arch: str) -> tuple[str, Any]:
    """(family, default config) of a registered architecture."""
    from stereo_unc.models.registry import get_entry

    e = get_entry(arch)
    return e.family, e.default_config


def default_heads(family: str, cfg: Any) -> int | None:
    """K of an architecture's default build: hybrid ``cfg.K``; the registry builds STTR without heads."""
    return int(cfg.K) if family == "hybrid" else getattr(cfg, "mog_k", None)


def load_predictor(weights: str = "default", *, arch: str | None = None,
                   family_cfg: tuple[str, Any] | None = None, heads: int | None | str = "default",
                   device: str = "cpu", threads: int | None = None, downsample: int | None = None
                   ) -> tuple[Any, dict[str, Any]]:
    """A Predictor for ``weights``, or for an untrained architecture (``arch`` name or ``family_cfg``).

    ``heads``: for untrained architectures, MoG components K (``None`` = no heads, ``"default"`` = the
    architecture's default). Returns (predictor, model info with the model file size).
    """
    from stereo_unc.inference.predictor import Predictor
    from stereo_unc.weights import get_record

    if arch is None and family_cfg is None:
        p = Predictor(weights, device=device, threads=threads, downsample=downsample)
        size = None
        src = Path(p.loaded.source)
        if src.is_file():
            size = src.stat().st_size
        else:
            rec = get_record(p.loaded.source)
            size = rec.path.stat().st_size if rec.path is not None and rec.path.is_file() else None
        info = {"weights": p.loaded.source, "untrained": False, "file_size_bytes": size,
                "file_size_note": "weights file on disk" if size is not None else "no weights file"}
        return p, info
    family, cfg = family_cfg if family_cfg is not None else arch_config(str(arch))
    k = default_heads(family, cfg) if heads == "default" else heads
    if k is not None and (not isinstance(k, int) or k < 1):
        raise OptionError(f"MoG components must be >= 1 (or no heads), got {k!r}")
    with tempfile.TemporaryDirectory(prefix="stereo-unc-profile-") as tmp:
        path = Path(tmp) / "untrained.pt"
        name = _save_untrained(family, cfg, k, path)
        p = Predictor(str(path), device=device, threads=threads, downsample=downsample)
    if k is None:
        strip_heads(p)
    buf = io.BytesIO()
    torch.save(p.model.state_dict(), buf)
    info = {"weights": None, "arch": name, "untrained": True, "file_size_bytes": buf.tell(),
            "file_size_note": "serialised state_dict (torch.save) of the untrained model"}
    return p, info
