"""STTR (Li et al., ICCV 2021), reimplemented checkpoint-compatibly, with optional MoG-EL heads."""

from typing import TYPE_CHECKING, Any

from .config import STTR_CONFIGS, STTRConfig

if TYPE_CHECKING:
    from .checkpoint import load_sttr_checkpoint
    from .model import STTR, build_sttr, normalize

_LAZY = {"STTR": "model", "build_sttr": "model", "normalize": "model", "load_sttr_checkpoint": "checkpoint"}


def __getattr__(name: str) -> Any:
    """The model and checkpoint code load on first use: the model registry lists the STTR configs without them
    (25 ms less on every start that uses another model)."""
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

__all__ = ["STTR", "STTRConfig", "STTR_CONFIGS", "build_sttr", "load_sttr_checkpoint", "normalize"]
