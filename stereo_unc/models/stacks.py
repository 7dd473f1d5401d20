"""The three conv stacks of a cue-head HybridStereo as modules of one input each: what stereo_unc.lite.export
exports as ONNX graphs, and (:class:`TorchStacks`) what the torch runtime runs inside stereo_unc.cue_hybrid.forward.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from stereo_unc.cue_hybrid import member_names


class Refine(nn.Module):
    """RefineUNet(x)[0]: the residual [N,1,H,W] (H, W multiples of 2^levels)."""

    def __init__(self, u: nn.Module) -> None:
        super().__init__()
        self.u = u

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.u(x)[0]


class Member(Refine):
    """A refinement ensemble member's residual [N,1,H,W] (HybridConfig.members): a Refine of ``model.members[i]``."""


class Unc(nn.Module):
    """RefineUNet(x, mog_full=False)[1]: MoG-EL raw parameters at 1/2 resolution [N,4K,H/2,W/2]."""

    def __init__(self, u: nn.Module) -> None:
        super().__init__()
        self.u = u

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.u(x, mog_full=False)[1]


class Cue(nn.Module):
    """CueHead.half: [N,4K(+1),ceil(H/2),ceil(W/2)] from the full-resolution cue maps (its 2x2 pooling included)."""

    def __init__(self, c: nn.Module) -> None:
        super().__init__()
        self.c = c

    def forward(self, cues: torch.Tensor) -> torch.Tensor:
        return self.c.half(cues)


#: wrapper class -> (the model's attribute it wraps, the wrapper's own attribute for it)
#: (every member's wrapper is a Member: their paths are summed under ``members``)
WRAPPERS = {"Refine": ("refine", "u"), "Unc": ("unc", "u"), "Cue": ("cue", "c"), "Member": ("members", "u")}


def model_path(path: str) -> str:
    """The model's module path (``refine.enc1``) of a module path whose outermost module is a wrapper of this
    module (``Refine.u.enc1``, as torch.utils.flop_counter names it); other paths as they are."""
    root, _, rest = path.partition(".")
    if root not in WRAPPERS:
        return path
    attr, inner = WRAPPERS[root]
    if rest == inner or rest.startswith(inner + "."):
        return attr + rest[len(inner):]
    return attr if not rest else f"{attr}.{rest}"


def conv_stacks(model: nn.Module) -> dict[str, tuple[nn.Module, int]]:
    """``refine`` / ``unc`` / ``cue`` of a cue-head HybridStereo, then its refinement ensemble members
    (stereo_unc.cue_hybrid.member_names): (module, input channels)."""
    out: dict[str, tuple[nn.Module, int]] = {"refine": (Refine(model.refine), model.refine.in_channels),
                                             "unc": (Unc(model.unc), model.unc.in_channels),
                                             "cue": (Cue(model.cue), model.cue.l1[0].in_channels)}
    members = getattr(model, "members", None) or []
    for name, m in zip(member_names(len(members)), members, strict=True):
        out[name] = (Member(m), m.in_channels)
    return out


class TorchStacks:
    """The stacks of ``model`` as stereo_unc.cue_hybrid.ConvStacks: numpy [C,H,W] in, numpy out, run by torch on the
    model's device (no gradients)."""

    def __init__(self, model: nn.Module) -> None:
        self._mods = {k: m for k, (m, _) in conv_stacks(model).items()}
        self._device = next(model.parameters()).device
        self._dtype = next(model.parameters()).dtype

    def _run(self, name: str, x: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            t = torch.from_numpy(np.ascontiguousarray(x))[None].to(self._device, self._dtype)
            return self._mods[name](t)[0].float().cpu().numpy()

    def refine(self, x: np.ndarray) -> np.ndarray:
        return self._run("refine", x)

    def unc(self, x: np.ndarray) -> np.ndarray:
        return self._run("unc", x)

    def cue(self, cues: np.ndarray) -> np.ndarray:
        return self._run("cue", cues)

    def member(self, i: int, x: np.ndarray) -> np.ndarray:
        return self._run(member_names(i + 1)[i], x)
