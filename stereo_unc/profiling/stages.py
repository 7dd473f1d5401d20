"""The stages of a model (named module paths) and what is attributed to each: FLOPs, parameters, time.

Stage attribution uses module paths (``FlopCounterMode``'s module tracking for FLOPs, forward hooks for
time, ``named_parameters`` prefixes for parameters). A stage that contains another stage is reported
exclusive of it (``regression/OT`` excludes ``CAL``; ``refine U-Net`` excludes ``MoG heads``); what lies in
no stage module is the family's residual stage (key ``""``), so the stages add up to the total.
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import nn

#: (stage name, module path) per model family, in forward order; a path inside another stage is nested
STAGES: dict[str, tuple[tuple[str, str], ...]] = {
    "sttr": (("backbone", "backbone"), ("tokenizer", "tokenizer"), ("position encoding", "pos_encoder"),
             ("transformer", "transformer"), ("regression/OT", "regression_head"),
             ("CAL", "regression_head.cal"), ("MoG heads", "mog_head")),
    "hybrid": (("coarse matching", "coarse"), ("refine U-Net", "refine"), ("MoG heads", "refine.mog_head"),
               ("uncertainty U-Net", "unc"), ("MoG heads (in the uncertainty U-Net)", "unc.mog_head"),
               ("refinement ensemble", "members"), ("cue head", "cue")),
}
#: stages whose module is not called as a whole: timed from the first named submodule's start to the last one's
#: end (a cue head runs through CueHead.half, its 2x2 pooling before ``l1`` is left in the residual stage)
SPANS: dict[str, tuple[str, str]] = {"cue": ("cue.l1", "cue.net")}
#: the part of the network in no stage module
RESIDUAL_STAGE = {
    "sttr": "other (input normalisation, glue)",
    "hybrid": "local cost (soft census + warps) and glue",
}


class NoMoGHead(nn.Module):
    """Stand-in for a hybrid model's MoG head: no parameters, one zero channel (the U-Net needs a tensor).

    A model carrying it has no "MoG heads" stage (:func:`model_stages`)."""

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        return y.new_zeros(y.shape[0], 1, y.shape[2], y.shape[3])


def _has_module(model: nn.Module, path: str) -> bool:
    try:
        return isinstance(model.get_submodule(path), nn.Module)
    except AttributeError:
        return False


def model_stages(model: nn.Module, family: str) -> list[tuple[str, str]]:
    """The (name, module path) stages present in ``model`` (absent ones, e.g. no MoG heads, are left out)."""
    return [(n, p) for n, p in STAGES.get(family, ())
            if _has_module(model, p) and not isinstance(model.get_submodule(p), NoMoGHead)]


def _nested(stages: list[tuple[str, str]]) -> dict[str, list[str]]:
    """For each stage path, the stage paths directly inside it."""
    paths = [p for _, p in stages]
    out: dict[str, list[str]] = {p: [] for p in paths}
    for c in paths:
        parents = [p for p in paths if c.startswith(p + ".")]
        if parents:
            out[max(parents, key=len)].append(c)
    return out


def exclusive(incl: dict[str, float], stages: list[tuple[str, str]], total: float) -> dict[str, float]:
    """Inclusive per-path values -> exclusive per stage path, plus the residual under key ``""``."""
    nest = _nested(stages)
    out = {p: incl.get(p, 0.0) - sum(incl.get(c, 0.0) for c in nest[p]) for p in nest}
    top = [p for p in nest if not any(p in kids for kids in nest.values())]
    out[""] = total - sum(incl.get(p, 0.0) for p in top)
    return out


def count_params(model: nn.Module, stages: list[tuple[str, str]]) -> dict[str, int]:
    """Parameters per stage path (exclusive of nested stages), residual under ``""``; sums to the total."""
    paths = sorted((p for _, p in stages), key=len, reverse=True)
    out = {p: 0 for p in paths}
    out[""] = 0
    for name, prm in model.named_parameters():
        owner = next((p for p in paths if name.startswith(p + ".")), "")
        out[owner] += prm.numel()
    return out


class StageTimer:
    """Forward pre/post hooks on the stage modules: inclusive seconds per path for the last forward(s)."""

    def __init__(self, model: nn.Module, paths: Sequence[str], cuda: bool) -> None:
        self.cuda = cuda
        self.seconds: dict[str, float] = defaultdict(float)
        self._start: dict[str, list[float]] = defaultdict(list)
        self._handles: list[Any] = []
        for p in paths:
            m = model.get_submodule(p)
            if isinstance(m, nn.ModuleList):  # e.g. the refinement ensemble: each member's forwards add up
                pairs = [(c, c) for c in m]
            elif p in SPANS:
                pairs = [(model.get_submodule(SPANS[p][0]), model.get_submodule(SPANS[p][1]))]
            else:
                pairs = [(m, m)]
            for first, last in pairs:
                self._handles.append(first.register_forward_pre_hook(self._pre(p)))
                self._handles.append(last.register_forward_hook(self._post(p)))

    def _now(self) -> float:
        if self.cuda:
            torch.cuda.synchronize()
        return time.perf_counter()

    def _pre(self, path: str) -> Callable[..., None]:
        def hook(module: nn.Module, args: Any) -> None:
            self._start[path].append(self._now())
        return hook

    def _post(self, path: str) -> Callable[..., None]:
        def hook(module: nn.Module, args: Any, output: Any) -> None:
            self.seconds[path] += self._now() - self._start[path].pop()
        return hook

    def reset(self) -> None:
        """Forget the seconds of earlier forwards."""
        self.seconds = defaultdict(float)

    def remove(self) -> None:
        """Take the hooks off the model."""
        for h in self._handles:
            h.remove()
        self._handles = []
