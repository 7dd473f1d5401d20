"""One way to run any registered model on a batch, whatever its family (used by training and inference)."""

from __future__ import annotations

import torch
from torch import nn

IMAGENET_MEAN = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
IMAGENET_STD = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)


def model_family(model: nn.Module) -> str:
    """``"hybrid"`` for the cost-volume models, ``"sttr"`` for STTR."""
    from stereo_unc.models.hybrid import HybridStereo

    return "hybrid" if isinstance(model, HybridStereo) else "sttr"


def mog_k(model: nn.Module) -> int | None:
    """Number of MoG components of the model's heads, or None for a model without heads."""
    k = getattr(model, "K", None)
    if k is None:
        k = getattr(model, "mog_k", None)
    return int(k) if k else None


def forward(
    model: nn.Module,
    left: torch.Tensor,
    right: torch.Tensor,
    *,
    prior_disp: torch.Tensor | None = None,
    prior_valid: torch.Tensor | None = None,
    max_disp: int | None = None,
    downsample: int | None = None,
    prior_right: torch.Tensor | None = None,
    prior_alt: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """Run ``model`` on RGB tensors in [0, 1] ([N,3,H,W]); returns the model's output dict.

    Hybrid models take the optional SGBM prior (``prior_right``: SGBM's right-view disparity, for a cue head;
    ``prior_alt``: the comparator's disparity, for a blend with ``cue_alt = "comparator"``) and disparity range;
    STTR takes ImageNet-normalised input (done here) and an optional attention stride.
    """
    if model_family(model) == "hybrid":
        kw: dict = {k: v for k, v in (("prior_right", prior_right), ("prior_alt", prior_alt)) if v is not None}
        return model(left, right, prior_disp=prior_disp, prior_valid=prior_valid, max_disp=max_disp, **kw)
    mean, std = IMAGENET_MEAN.to(left), IMAGENET_STD.to(left)
    kwargs = {"downsample": downsample} if downsample else {}
    return model((left - mean) / std, (right - mean) / std, **kwargs)
