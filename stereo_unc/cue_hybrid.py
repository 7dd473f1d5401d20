"""The inference forward of a cue-head SGBM-prior hybrid (the shipped default), in numpy, given its three conv stacks.

Both runtimes run this one function: the torch runtime with the stacks as torch modules
(stereo_unc.models.stacks.TorchStacks), the lite runtime with the ONNX graphs exported from the same modules and
run by cv2.dnn (stereo_unc.lite.model). Everything between the stacks is gradient-free and comes from
stereo_unc.classical (census, row features, cue maps, resampling) and stereo_unc.mogel_maps (the branch's log
variance). stereo_unc.models.hybrid.HybridStereo.forward is the differentiable form that training and FGSM use;
tests/test_cues.py checks the two agree.

The configuration :func:`check_supported` accepts: an SGBM prior, the uncertainty U-Net (``unc_branch``), the cue
head, with or without its blend (``cue_blend``) towards SGBM's kept matches (``cue_alt = "kept"``), optional fill /
border features and residual bounds, and a refinement ensemble (``members``): more refinement U-Nets run on the
same input and blended with the same weight, whose spread (:func:`ensemble_variance`) is returned as ``ens_var``.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from stereo_unc.classical.census import census_bits, local_cost, sigmoid, to_grey
from stereo_unc.classical.cues import cue_features
from stereo_unc.classical.resample import bilinear, pad_replicate
from stereo_unc.classical.rows import border_inputs, fill_inputs, kept_prior_fill, row_neighbours
from stereo_unc.errors import OptionError
from stereo_unc.mogel_maps import branch_log_variance

#: configuration values this forward implements (HybridConfig field -> required value)
REQUIRED: dict[str, Any] = {"prior": "sgbm", "unc_branch": True, "cue_head": True, "head_full": False,
                            "unc_curve": False}
#: ImageNet normalisation of the refinement's image input (stereo_unc.models.matching.IMAGENET_MEAN / _STD)
_MEAN = np.array([0.485, 0.456, 0.406], np.float32).reshape(3, 1, 1)
_STD = np.array([0.229, 0.224, 0.225], np.float32).reshape(3, 1, 1)


class UnsupportedModelError(OptionError):
    """The model has a part this forward does not implement."""


class ConvStacks(Protocol):
    """The three conv stacks of a cue-head hybrid, each on one float32 [C,H,W] image (batch axis dropped)."""

    def refine(self, x: np.ndarray) -> np.ndarray:
        """The refinement U-Net's residual [1,H,W] (H, W multiples of 2^levels)."""
        ...

    def unc(self, x: np.ndarray) -> np.ndarray:
        """The uncertainty U-Net's raw MoG-EL parameters at 1/2 resolution [4K,H/2,W/2]."""
        ...

    def cue(self, cues: np.ndarray) -> np.ndarray:
        """The cue head at 1/2 resolution: raw MoG-EL parameters and the blend logit last [4K+1,ceil(H/2),ceil(W/2)]."""
        ...

    def member(self, i: int, x: np.ndarray) -> np.ndarray:
        """Refinement ensemble member ``i``'s residual [1,H,W] on the refinement's input (models with members)."""
        ...


def member_names(n: int) -> tuple[str, ...]:
    """The names of ``n`` refinement ensemble members' conv stacks (and lite graphs): ``member0``, ``member1``, ..."""
    return tuple(f"member{i}" for i in range(n))


def check_supported(cfg: dict[str, Any]) -> None:
    """Refuse (one line) a model configuration this forward does not implement."""
    bad = [f"{k} = {cfg.get(k)!r} (needs {v!r})" for k, v in REQUIRED.items() if cfg.get(k, None) != v]
    if cfg.get("cue_blend") and cfg.get("cue_alt", "kept") != "kept":
        bad.append(f"cue_alt = {cfg.get('cue_alt')!r} (needs 'kept')")
    if bad:
        raise UnsupportedModelError(f"this model is not a cue-head SGBM hybrid: {'; '.join(bad)}")


def supported(cfg: dict[str, Any]) -> bool:
    """Whether :func:`forward` implements this configuration."""
    try:
        check_supported(cfg)
    except UnsupportedModelError:
        return False
    return True


def forward(cfg: Any, stacks: ConvStacks, left: np.ndarray, right: np.ndarray, d0: np.ndarray, valid: np.ndarray,
            d_right: np.ndarray, keep_cues: bool = False) -> dict[str, np.ndarray]:
    """One pair through the model (``cfg``: the HybridConfig fields as attributes).

    ``left`` / ``right``: float32 RGB [3,H,W] in [0, 1]; ``d0`` / ``valid``: the SGBM prior (filled disparity,
    validity 0 / 1) and ``d_right`` SGBM's right-view disparity (NaN = none), [H,W]. Returns ``disp`` (the refined
    disparity gamma, with ``cue_blend`` the cue head's blend of it with the kept prior, [H,W]), ``prior`` (d0
    clamped at 0) and ``mog_half`` (raw MoG-EL parameters [4K,ceil(H/2),ceil(W/2)], alpha floor not applied);
    with ``keep_cues`` also ``cues``, the cue head's input maps [C,H,W], and ``refine_in``, the refinement U-Net's
    input maps [C',H,W] before padding (what stereo_unc.training.adapt_refine fine-tunes the refinement on); with
    ``cfg.members`` also ``ens_var``, the variance of ``disp`` and the members' disparities [H,W]."""
    h, w = d0.shape
    d0 = np.maximum(d0, np.float32(0.0))
    r = int(cfg.radius)
    offsets = range(-r, r + 1)
    cr = int(cfg.census_radius)
    bl, br = census_bits(to_grey(left), cr), census_bits(to_grey(right), cr)
    cost = local_cost(bl, br, d0, offsets)
    parts = [(left - _MEAN) / _STD, (np.log1p(d0) / np.float32(4.0))[None], valid[None], cost]
    if cfg.fill_features or cfg.border_features:
        nb = row_neighbours(d0, valid)
        if cfg.fill_features:
            parts.append(fill_inputs(nb))
        if cfg.border_features:
            parts.append(border_inputs(d0, nb))
    x = np.concatenate(parts, 0)
    del parts, cost
    refine_in = x if keep_cues else None
    mult = 2 ** int(cfg.levels)
    ph, pw = (-h) % mult, (-w) % mult
    x = pad_replicate(x, ph, pw)
    gamma = _refined(cfg, d0, valid, stacks.refine(x)[0, :h, :w])
    members = [_refined(cfg, d0, valid, stacks.member(i, x)[0, :h, :w]) for i in range(int(getattr(cfg, "members", 0)))]
    at_gamma = np.concatenate([local_cost(bl, br, gamma, offsets), np.tanh((gamma - d0) / np.float32(4.0))[None]], 0)
    del bl, br
    extra = np.concatenate([x, pad_replicate(at_gamma, ph, pw)], 0)
    del x
    half = stacks.unc(extra)
    del extra
    k = int(cfg.K)
    log_var = branch_log_variance(half, k, float(cfg.alpha_min), (h + ph, w + pw), crop=(h, w))
    cues = cue_features(left, d0, valid, gamma, d_right.astype(np.float32, copy=False), at_gamma, log_var)
    cue_half = stacks.cue(cues)
    if cfg.cue_blend:
        logit = bilinear(cue_half[-1:], (h, w))[0]
        alt = kept_prior_fill(d0, valid)
        wgt = sigmoid(logit)
        gamma = alt + wgt * (gamma - alt)  # the blend a + sigmoid(logit) (gamma - a)
        members = [alt + wgt * (g - alt) for g in members]
    out = {"disp": gamma.astype(np.float32, copy=False), "prior": d0, "mog_half": cue_half[: 4 * k]}
    if members:
        out["ens_var"] = ensemble_variance([out["disp"], *members])
    if keep_cues:
        out["cues"] = cues
        out["refine_in"] = refine_in
    return out


def _refined(cfg: Any, d0: np.ndarray, valid: np.ndarray, res: np.ndarray) -> np.ndarray:
    """gamma = max(d0 + delta, 0) from a refinement U-Net's raw residual ``res`` [H,W]: delta = residual_scale *
    res, bounded to +-trusted_residual (tanh) where the prior is valid and +-hole_residual elsewhere (0 =
    unbounded); stereo_unc.models.hybrid.refined_disparity in numpy."""
    delta = np.float32(cfg.residual_scale) * res
    bound, hole = float(cfg.trusted_residual), float(cfg.hole_residual)
    if bound > 0 or hole > 0:
        b_t = np.float32(bound) * np.tanh(delta / np.float32(bound)) if bound > 0 else delta
        b_h = np.float32(hole) * np.tanh(delta / np.float32(hole)) if hole > 0 else delta
        delta = np.where(valid > 0.5, b_t, b_h)
    return np.maximum(d0 + delta, np.float32(0.0))


def ensemble_variance(disps: list[np.ndarray]) -> np.ndarray:
    """The variance over an ensemble's disparities [H,W] (each member equally weighted, divided by their number):
    the spread that the members' training leaves open, float32 [H,W]."""
    st = np.stack(disps).astype(np.float64)
    return st.var(axis=0).astype(np.float32)
