"""Registry of named model architectures (timm-style): ``create_model(name, **overrides)``.

A *model name* picks an architecture family and a default config; a *weights name* (weights_spec/) picks
trained parameters for one of these models. ``list_models()`` lists the names.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

from torch import nn

from stereo_unc.errors import WeightsError


@dataclass(frozen=True)
class ModelEntry:
    name: str
    family: str  # "hybrid" | "sttr"
    description: str
    build: Callable[..., nn.Module]
    default_config: Any


_REGISTRY: dict[str, ModelEntry] = {}


def register(entry: ModelEntry) -> None:
    _REGISTRY[entry.name] = entry


def list_models() -> list[str]:
    _ensure_registered()
    return sorted(_REGISTRY)


def get_entry(name: str) -> ModelEntry:
    _ensure_registered()
    if name not in _REGISTRY:
        raise WeightsError(f"unknown model architecture {name!r}; known: {', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[name]


def config_for(name: str, overrides: dict[str, Any] | None = None) -> Any:
    """The default config of ``name`` with ``overrides`` applied (unknown keys are an error)."""
    entry = get_entry(name)
    cfg = entry.default_config
    if overrides:
        known = set(cfg.__dataclass_fields__)
        bad = sorted(set(overrides) - known)
        if bad:
            raise WeightsError(f"unknown config keys for model {name!r}: {', '.join(bad)}")
        cfg = replace(cfg, **overrides)
    return cfg


def create_model(name: str, config: dict[str, Any] | None = None) -> nn.Module:
    """Build an untrained model by registered name, with optional config overrides.

    For STTR configs the extra key ``K`` adds MoG-EL heads with K components (absent or None: plain STTR)."""
    entry = get_entry(name)
    over = dict(config or {})
    if entry.family == "sttr":
        k = over.pop("K", None)
        over.pop("name", None)
        return entry.build(config_for(name, over), k)
    return entry.build(config_for(name, over))


def model_config(model: nn.Module) -> dict[str, Any]:
    """The config dict that ``create_model(name, config)`` rebuilds ``model`` from (saved in checkpoints)."""
    from dataclasses import asdict

    cfg = getattr(model, "cfg", None)
    if cfg is None:
        return {}
    d = asdict(cfg)
    if hasattr(model, "mog_head"):  # STTR: heads are not part of STTRConfig
        d["K"] = getattr(model, "mog_k", None)
    return d


def _ensure_registered() -> None:
    if _REGISTRY:
        return
    from stereo_unc.models.hybrid import HybridConfig, HybridStereo

    register(ModelEntry("hybrid-sgbm", "hybrid",
                        "SGBM (hand-crafted census cost, semi-global aggregation) initial disparity + full-resolution "
                        "learned refinement U-Net with local soft-census cost and MoG-EL heads",
                        HybridStereo, HybridConfig(prior="sgbm")))
    register(ModelEntry("cv-census", "hybrid",
                        "soft-census cost volume at 1/4 res + learned (2+1)-D aggregation + soft-argmin, then the "
                        "same refinement and MoG-EL heads",
                        HybridStereo, HybridConfig(prior="census")))
    register(ModelEntry("cv-learned", "hybrid",
                        "learned features + group-wise correlation volume at 1/4 res + (2+1)-D aggregation + "
                        "soft-argmin, then the same refinement and MoG-EL heads",
                        HybridStereo, HybridConfig(prior="learned")))
    try:
        from stereo_unc.models.sttr.config import STTR_CONFIGS
    except ImportError:  # STTR package not importable: hybrid models only
        return

    for key, cfg in STTR_CONFIGS.items():
        register(ModelEntry(key, "sttr", f"STTR (Li et al., ICCV 2021): {cfg.description}", _build_sttr, cfg))


def _build_sttr(cfg: Any, mog_k: int | None = None) -> nn.Module:
    """stereo_unc.models.sttr.build_sttr, imported when an STTR model is first built."""
    from stereo_unc.models.sttr.model import build_sttr

    return build_sttr(cfg, mog_k)
