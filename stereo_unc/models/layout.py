"""Memory layout of the hybrid models' convolution stacks at inference (NHWC, "channels last")."""

from __future__ import annotations

import torch
from torch import nn


def channels_last(weight: torch.Tensor) -> bool:
    """Whether a convolution stack was switched to NHWC (:func:`use_channels_last`): its first weight says."""
    return weight.dim() == 4 and weight.shape[1] > 1 and not weight.is_contiguous() \
        and weight.is_contiguous(memory_format=torch.channels_last)


def use_channels_last(model: nn.Module) -> nn.Module:
    """Switch the 2-D convolutions of a hybrid model to NHWC (channels-last) weights, in place, for inference.

    oneDNN runs these 3x3 convolutions about twice as fast on NHWC as on NCHW (0.42 -> 0.22 s of the default's
    0.5 s of convolutions at 741x497, 2 cores). The U-Nets and the cue head convert their input once and return
    NCHW outputs, so the per-pixel code around them (gathers, moments) keeps the layout it is fast on; results
    equal the NCHW ones to float rounding. The predictor does this for the hybrid weights it loads itself."""
    for m in model.modules():
        if isinstance(m, nn.Conv2d):  # Conv3d (the learned coarse matcher) keeps its layout
            m.weight.data = m.weight.data.contiguous(memory_format=torch.channels_last)
    return model
