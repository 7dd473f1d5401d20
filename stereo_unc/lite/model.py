"""The lite runtime's model: a cue-head HybridStereo (the shipped default) whose three conv stacks are the ONNX graphs
exported from its torch modules (stereo_unc.lite.export), run by cv2.dnn; its forward is stereo_unc.cue_hybrid's,
the one that the torch runtime runs with the modules themselves.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from stereo_unc.cue_hybrid import check_supported, member_names
from stereo_unc.cue_hybrid import forward as cue_forward
from stereo_unc.lite.graphs import Graph


class LiteHybrid:
    """The model: ``cfg`` (the HybridConfig fields as attributes) and the three graphs (stereo_unc.lite.graphs), with
    its refinement ensemble members' graphs, which are its :class:`stereo_unc.cue_hybrid.ConvStacks`."""

    def __init__(self, config: dict[str, Any], paths: dict[str, Path]) -> None:
        check_supported(config)
        self.cfg = SimpleNamespace(**config)
        self.refine = Graph(paths["refine"])
        self.unc = Graph(paths["unc"])
        self.cue = Graph(paths["cue"])
        self.member_paths = [paths[name] for name in member_names(int(getattr(self.cfg, "members", 0)))]

    def member(self, i: int, x: np.ndarray) -> np.ndarray:
        """Refinement ensemble member ``i``'s graph (stereo_unc.cue_hybrid.ConvStacks.member), read for this call
        (about 10 ms) and released after it: OpenCV keeps a graph's layer outputs while it exists, so holding
        every member would add a refinement's activations per member to the peak memory."""
        return Graph(self.member_paths[i])(x)

    @property
    def K(self) -> int:  # noqa: N802 - the paper's symbol
        return int(self.cfg.K)

    def forward(self, left: np.ndarray, right: np.ndarray, d0: np.ndarray, valid: np.ndarray,
                d_right: np.ndarray) -> dict[str, np.ndarray]:
        """stereo_unc.cue_hybrid.forward with these graphs."""
        return cue_forward(self.cfg, self, left, right, d0, valid, d_right)
