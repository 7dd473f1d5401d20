"""Cost-volume stereo networks with MoG-EL heads, for CPU training and inference.

One architecture, three ways to get the initial disparity d0 (``HybridConfig.prior``):

- ``"sgbm"``: OpenCV semi-global matching of a hand-crafted cost (classical, no parameters);
- ``"census"``: a soft-census cost volume at 1/4 resolution, learned (2+1)-D aggregation, soft-argmin;
- ``"learned"``: learned features, a group-wise correlation volume at 1/4 resolution, the same aggregation.

Then a shared full-resolution refinement U-Net reads the left image, d0, its validity and a local soft-census
cost around d0 (offsets -R..R), and outputs a zero-initialised residual (gamma = d0 + residual) and the MoG-EL
parameters (K responsibilities, nu, alpha, beta) per pixel: the raw layout of ``stereo_unc.mogel.activate``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from stereo_unc import mogel, mogel_maps
from stereo_unc.classical import rows
from stereo_unc.classical.cues import N_BASE_CUES
from stereo_unc.models.cues import CueHead, cue_features, from_numpy_like, to_numpy
from stereo_unc.models.layout import channels_last
from stereo_unc.models.matching import (
    census_bits,
    census_volume,
    cost_curve_features,
    groupwise_correlation_volume,
    local_cost,
    to_grey,
)

if TYPE_CHECKING:
    from stereo_unc.classical.sgbm import SGBMResult


@dataclass(frozen=True)
class HybridConfig:
    """Architecture of a cost-volume model (see module docstring)."""

    prior: str = "sgbm"  # "sgbm" | "census" | "learned"
    K: int = 20  # MoG components
    width: int = 16  # channels at full resolution; doubled-ish per level
    levels: int = 4  # U-Net downsamplings (receptive field for hole filling)
    radius: int = 4  # local cost offsets -radius..radius (pixels)
    census_radius: int = 2
    agg_channels: int = 16  # (2+1)-D aggregation channels (census / learned priors)
    agg_blocks: int = 3
    max_disp: int = 192  # default disparity range (pixels at the input resolution)
    residual_scale: float = 4.0
    # Where the prior is valid (SGBM passed its left-right / uniqueness checks) the residual is bounded to
    # +-trusted_residual px (bound * tanh(r / bound)): refinement may sharpen, not overrule, a verified match.
    # Holes (SGBM invalid, filled) are free. 0 disables the bound.
    trusted_residual: float = 0.0
    hole_residual: float = 0.0  # the same bound where the prior is not valid (0 = unbounded)
    # SGBM prior run on views padded on the left, so the leftmost numDisparities columns get matches too.
    sgbm_pad: bool = False
    # With sgbm_pad: matches in the padded band (the leftmost numDisparities columns, where one view's window
    # reaches into black padding and the left-right check has nothing to verify against) are kept as d0 but
    # marked not valid, so the residual there is free and the hole-filling inputs ignore them.
    pad_untrusted: bool = False
    # With sgbm_pad: what the right view's padding holds, "black" or "noise" (stereo_unc.classical.sgbm.PAD_FILLS):
    # black padding can win in dark, flat regions and fill the left band with near-maximal disparities.
    pad_fill: str = "black"
    # Hole-filling inputs: per pixel, the nearest valid prior value to the left and to the right along the row,
    # and the distances to them (4 extra input channels, appended last).
    fill_features: bool = False
    # Image-border inputs: tanh((x - d) / 16) for d = d0 and the nearest valid prior values left and right: where
    # it is negative, that disparity puts the match left of the right view's first column (no match exists
    # there, so the answer must be extrapolated). A translation-equivariant CNN cannot tell this from the image
    # (3 extra input channels, appended after the fill features).
    border_features: bool = False
    # Full-resolution uncertainty branch: a small CNN reads the refinement's inputs, its full-resolution
    # features, the census cost around the FINAL disparity gamma (offsets -radius..radius) and the size of the
    # residual, and adds to the MoG-EL parameters of the 1/2-resolution head (last layer zero-initialised, so
    # a model widened by --init-from starts where its source was). Hand-crafted matching evidence at the
    # answer itself is the same on any image domain; the half-resolution head only sees learned features.
    # No shipped weights use it: head-only training did not improve ranking on synthetic data
    # (configs/hybrid-sgbm-head.toml).
    head_full: bool = False
    # Separate uncertainty U-Net (a second RefineUNet without the residual path): the refinement U-Net then
    # only produces gamma, and the MoG-EL parameters come from the branch, which reads the refinement's inputs
    # plus the census cost around the final gamma (offsets -radius..radius) and tanh((gamma - d0) / 4). Lets
    # the uncertainty features be trained without moving gamma (freeze ``refine``); ``init.copy =
    # ["refine->unc"]`` starts the branch as a copy of a source's U-Net and MoG head (new inputs at zero), so
    # it starts exactly at the source's uncertainty.
    unc_branch: bool = False
    # With unc_branch: three more branch inputs from the whole census cost curve at 1/2 resolution
    # (stereo_unc.models.matching.cost_curve_features): the cost at gamma, gamma's margin over the best
    # competing match >= 4 px away, and how flat the curve is. The window around gamma cannot see a competing
    # match further away (repetitive texture) or a curve that is flat everywhere (no texture). No shipped weights
    # use it: synthetic AUSE-EPE 1-2 % lower, but slower and no better on real pairs.
    unc_curve: bool = False
    # Classical-cue uncertainty head (stereo_unc.models.cues.CueHead): left-right consistency of SGBM and of
    # gamma against SGBM's right-view disparity, SGBM validity and distance to its holes, texture, brightness,
    # the image border, the census cost at gamma and the uncertainty branch's own log variance, read by a small
    # dilated CNN at 1/2 resolution that outputs the MoG-EL parameters (replacing the branch's). Trained on real
    # pairs with everything else frozen (stereo_unc.training.cue_fit); gamma is unchanged.
    cue_head: bool = False
    cue_width: int = 24
    # With cue_head: one more head output, a per-pixel weight w = sigmoid(.) that moves the final disparity
    # between SGBM's kept matches and the refinement, a + w (gamma - a) with a = kept_prior_fill(d0, valid)
    # (SGBM's verified matches, holes and the padded band filled by the KITTI devkit's row rule, i.e. close to
    # the plain comparator); starts at w ~ 0.95, near gamma. Lets real-data training fall back to SGBM where,
    # on real images, its own match was better than the synthetic-trained refinement.
    cue_blend: bool = False
    # With cue_blend: the blend's other end a. "kept": kept_prior_fill(d0, valid) of the model's own SGBM prior
    # (computed on the exposure-gained, padded pair). "comparator": the plain comparator itself, SGBM on the pair
    # as given (no gain, no padding, its own range pass) devkit-filled (the ``prior_alt`` input; computed here
    # when not given), so that where the head falls back it gives exactly what ``--weights sgbm`` gives.
    cue_alt: str = "kept"
    # Refinement ensemble (cue-head hybrids): this many more refinement U-Nets of ``refine``'s shape, fine-tuned
    # from it on bootstraps of real pairs (stereo_unc.training.ensemble). The inference forward runs each on the
    # same inputs and blends it as the cue head blends gamma; the variance of these disparities and the model's
    # own is the epistemic variance the predictor reports (stereo_unc.mogel_maps.ensemble_split). The disparity
    # is the model's own; the differentiable forward (training, FGSM) does not run the members.
    members: int = 0
    # Floor of the evidential alpha (stereo_unc.mogel.alpha_floor_raw). 1 is the paper's activation; models
    # trained with it can put alpha at 1 + EPS on nearly every pixel, so their variances are ~1e6 times the
    # squared Student-t scale.
    alpha_min: float = 1.0
    # Post-hoc calibration (no parameters; set at export from the synthetic validation set): the predictor
    # scales the predictive distribution about gamma by this factor (stereo_unc.mogel.rescale).
    calibration_scale: float = 1.0
    # With it, the scale becomes per pixel: calibration_scale * V^calibration_power, V the pixel's total variance
    # (stereo_unc.mogel.rescale; ranking unchanged). Fitted on real pairs (stereo_unc.training.real_calibration).
    calibration_power: float = 0.0
    # Then every component's alpha -> t alpha, beta -> t beta (Student-t degrees of freedom times t, same scale;
    # stereo_unc.mogel.rescale): t < 1 gives heavier tails. Fitted with the two above on real pairs.
    calibration_tail: float = 1.0
    # Then the scale of each image times (T / 6)^c, T its texture (stereo_unc.mogel_maps.image_scale): one
    # number per image, fitted with the three above on real pairs and their rescaled / grey copies.
    calibration_texture_power: float = 0.0

    def to_dict(self) -> dict:
        return asdict(self)


def _conv(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    """3x3 conv + LeakyReLU. No normalisation layer anywhere in these models: every output pixel depends only
    on its receptive field, so results do not depend on image size, batch content or tiling."""
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1), nn.LeakyReLU(0.1))


class _Res(nn.Module):
    def __init__(self, c: int) -> None:
        super().__init__()
        self.a = _conv(c, c)
        self.b = nn.Conv2d(c, c, 3, 1, 1)
        nn.init.normal_(self.b.weight, std=1e-3)  # start near identity

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.leaky_relu(x + self.b(self.a(x)), 0.1)


class _Agg21(nn.Module):
    """(2+1)-D residual block on a [N,C,D,H,W] volume: 3x3 spatial conv, then 3-tap conv along disparity."""

    def __init__(self, c: int) -> None:
        super().__init__()
        self.s = nn.Conv3d(c, c, (1, 3, 3), padding=(0, 1, 1))
        self.d = nn.Conv3d(c, c, (3, 1, 1), padding=(1, 0, 0))
        nn.init.normal_(self.d.weight, std=1e-3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.leaky_relu(self.s(x), 0.1)
        return F.leaky_relu(x + self.d(y), 0.1)


class CoarseMatcher(nn.Module):
    """Initial disparity from a 1/4-resolution cost volume (census or learned) by soft-argmin."""

    def __init__(self, cfg: HybridConfig) -> None:
        super().__init__()
        self.kind = cfg.prior
        c = cfg.agg_channels
        if self.kind == "learned":
            self.features = nn.Sequential(_conv(3, 16, 2), _Res(16), _conv(16, 32, 2), _Res(32), nn.Conv2d(32, 32, 1))
            cin = 8
        else:
            cin = 1
        self.stem = nn.Sequential(nn.Conv3d(cin, c, (1, 3, 3), padding=(0, 1, 1)), nn.LeakyReLU(0.1))
        self.blocks = nn.Sequential(*[_Agg21(c) for _ in range(cfg.agg_blocks)])
        self.out = nn.Conv3d(c, 1, (3, 3, 3), padding=1)
        self.census_radius = cfg.census_radius

    def forward(self, left: torch.Tensor, right: torch.Tensor, max_disp: int) -> torch.Tensor:
        levels = max(2, int(np.ceil(max_disp / 4.0)))
        if self.kind == "learned":
            fl, fr = self.features(torch.cat([left, right], 0)).chunk(2, 0)
            vol = groupwise_correlation_volume(fl, fr, levels, 8)
        else:
            gl = F.avg_pool2d(to_grey(left), 4)
            gr = F.avg_pool2d(to_grey(right), 4)
            vol = census_volume(census_bits(gl, self.census_radius), census_bits(gr, self.census_radius), levels)
            vol = vol.unsqueeze(1)
        logits = self.out(self.blocks(self.stem(vol))).squeeze(1)  # [N,D,h,w]
        prob = torch.softmax(logits, 1)
        d = torch.arange(levels, dtype=prob.dtype, device=prob.device).view(1, -1, 1, 1)
        coarse = (prob * d).sum(1, keepdim=True) * 4.0
        return F.interpolate(coarse, size=left.shape[-2:], mode="bilinear", align_corners=False)


class RefineUNet(nn.Module):
    """Refinement U-Net: a light full-resolution path and the bulk of the work at 1/2 .. 1/2^levels.

    The MoG-EL head runs at 1/2 resolution and is bilinearly upsampled (as ELFNet upsamples its heads);
    the residual disparity is produced at full resolution from the upsampled decoder features and a
    full-resolution skip, so edges stay sharp.
    """

    def __init__(self, cfg: HybridConfig, extra_in: int = 0, residual: bool = True, mog: bool = True) -> None:
        super().__init__()
        w = cfg.width
        full = max(8, w // 2)
        chans = [w * (2 * i if i else 1) for i in range(cfg.levels)]  # 1/2 .. 1/2^levels: 16, 32, 64, 96
        ncost = 2 * cfg.radius + 1
        self.in_channels = (3 + 2 + ncost + (4 if cfg.fill_features else 0) + (3 if cfg.border_features else 0)
                            + extra_in)
        self.full_channels = full
        self.full = _conv(self.in_channels, full)
        self.to_half = nn.Sequential(_conv(full, chans[0], 2), _Res(chans[0]))
        self.down = nn.ModuleList([nn.Sequential(_conv(chans[i], chans[i + 1], 2), _Res(chans[i + 1]))
                                   for i in range(len(chans) - 1)])
        self.up = nn.ModuleList([nn.Sequential(_conv(chans[i + 1] + chans[i], chans[i]), _Res(chans[i]))
                                 for i in reversed(range(len(chans) - 1))])
        self.fuse: nn.Module | None = None
        self.res_head: nn.Module | None = None
        self.mog_head: nn.Module | None = None
        if residual:
            self.fuse = nn.Sequential(_conv(chans[0] + full, full), nn.Conv2d(full, full, 3, 1, 1),
                                      nn.LeakyReLU(0.1))
            self.res_head = nn.Conv2d(full, 1, 3, 1, 1)
            nn.init.zeros_(self.res_head.weight)
            nn.init.zeros_(self.res_head.bias)
        if mog:
            self.mog_head = nn.Sequential(_conv(chans[0], chans[0]), nn.Conv2d(chans[0], 4 * cfg.K, 1))

    def forward(self, x: torch.Tensor, mog_full: bool = True
                ) -> tuple[torch.Tensor | None, torch.Tensor | None, torch.Tensor]:
        """Residual [N,1,H,W], MoG-EL raw parameters [N,4K,H,W] (each None where this U-Net was built without
        that output) and the full-resolution features f0. ``mog_full=False``: the MoG-EL parameters at the
        head's own 1/2 resolution [N,4K,H/2,W/2] (H, W multiples of 2^levels), before the bilinear upsampling."""
        cl = channels_last(self.full[0].weight)
        if cl:  # inference layout (use_channels_last): the convolutions run on NHWC, outputs come back NCHW
            x = x.contiguous(memory_format=torch.channels_last)
        f0 = self.full(x)
        feats = [self.to_half(f0)]
        for d in self.down:
            feats.append(d(feats[-1]))
        y = feats[-1]
        for i, u in enumerate(self.up):
            skip = feats[len(feats) - 2 - i]
            y = F.interpolate(y, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            y = u(torch.cat([y, skip], 1))
        mog = res = None
        if self.mog_head is not None:
            mog = self.mog_head(y)
            if mog_full:
                mog = F.interpolate(mog, size=x.shape[-2:], mode="bilinear", align_corners=False)
        if self.res_head is not None and self.fuse is not None:
            yf = F.interpolate(y, size=x.shape[-2:], mode="bilinear", align_corners=False)
            res = self.res_head(self.fuse(torch.cat([yf, f0], 1)))
        if cl:
            res, mog, f0 = (None if t is None else t.contiguous() for t in (res, mog, f0))
        return res, mog, f0  # type: ignore[return-value]


class FullResHead(nn.Module):
    """``HybridConfig.head_full``: additive full-resolution correction of the MoG-EL raw parameters."""

    def __init__(self, cin: int, K: int, width: int = 16) -> None:  # noqa: N803
        super().__init__()
        self.net = nn.Sequential(_conv(cin, width), _conv(width, width), nn.Conv2d(width, 4 * K, 1))
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class HybridStereo(nn.Module):
    """Initial disparity (SGBM or a 1/4-res cost volume) + full-resolution MoG-EL refinement.

    ``forward(left, right)`` takes RGB in [0, 1] as [N,3,H,W]; for ``prior="sgbm"`` the classical disparity
    and its validity may be passed in (``prior_disp``, ``prior_valid``, [N,1,H,W]) or are computed here.
    Returns a dict: ``disp`` [N,H,W] (gamma), ``prior`` [N,H,W] (d0), ``mog_raw`` [N,H,W,1+4K].
    """

    def __init__(self, cfg: HybridConfig) -> None:
        super().__init__()
        if cfg.prior not in ("sgbm", "census", "learned"):
            raise ValueError(f"unknown prior {cfg.prior!r}")
        self.cfg = cfg
        if cfg.unc_branch and cfg.head_full:
            raise ValueError("unc_branch and head_full are alternatives: choose one")
        if cfg.pad_fill not in ("black", "noise"):  # stereo_unc.classical.sgbm.PAD_FILLS
            raise ValueError(f"pad_fill must be 'black' or 'noise', got {cfg.pad_fill!r}")
        self.coarse = CoarseMatcher(cfg) if cfg.prior != "sgbm" else None
        ncost = 2 * cfg.radius + 1
        self.refine = RefineUNet(cfg, mog=not cfg.unc_branch)
        if cfg.unc_curve and not cfg.unc_branch:
            raise ValueError("unc_curve adds inputs to the uncertainty U-Net: it needs unc_branch")
        extra = ncost + 1 + (3 if cfg.unc_curve else 0)
        self.unc = RefineUNet(cfg, extra_in=extra, residual=False) if cfg.unc_branch else None
        if cfg.cue_blend and not cfg.cue_head:
            raise ValueError("cue_blend is an output of the cue head: it needs cue_head")
        self.cue = (CueHead(N_BASE_CUES + ncost + 1, cfg.K, cfg.cue_width, blend=cfg.cue_blend)
                    if cfg.cue_head else None)
        if cfg.members and not cfg.cue_head:
            raise ValueError("members needs cue_head (the inference forward that runs them is the cue hybrid's)")
        self.members = (nn.ModuleList([RefineUNet(cfg, mog=not cfg.unc_branch) for _ in range(cfg.members)])
                        if cfg.members else None)
        self.head = (FullResHead(self.refine.in_channels + self.refine.full_channels + ncost + 1, cfg.K)
                     if cfg.head_full else None)
        self.register_buffer("offsets", torch.arange(-cfg.radius, cfg.radius + 1, dtype=torch.float32), False)
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1), False)
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1), False)

    @property
    def K(self) -> int:
        return self.cfg.K

    def forward(
        self,
        left: torch.Tensor,
        right: torch.Tensor,
        prior_disp: torch.Tensor | None = None,
        prior_valid: torch.Tensor | None = None,
        max_disp: int | None = None,
        prior_right: torch.Tensor | None = None,
        prior_alt: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """``prior_right``: SGBM's right-view disparity [N,1,H,W] (NaN = none), read by the cue head
        (``cfg.cue_head``); ``prior_alt``: the blend's other end with ``cfg.cue_alt == "comparator"``
        [N,1,H,W]. Each is computed here when not given.

        This is the differentiable forward (training, FGSM) of every configuration. Without gradients the torch
        predictor runs a cue-head model through stereo_unc.cue_hybrid.forward instead, the numpy forward the lite
        runtime runs too, with this model's conv stacks (stereo_unc.models.stacks)."""
        max_disp = int(max_disp or self.cfg.max_disp)
        n, _, h, w = left.shape
        if self.coarse is None:
            if prior_disp is None:
                prior_disp, prior_valid = sgbm_prior(left, right, max_disp, self.cfg)
            d0 = prior_disp
            valid = prior_valid.to(left.dtype) if prior_valid is not None else torch.ones_like(d0)
        else:
            d0 = self.coarse(left, right, max_disp)
            valid = torch.ones_like(d0)
        d0 = d0.clamp(min=0.0)
        r = self.cfg.census_radius
        grey = to_grey(torch.cat([left, right], 0))
        bits = census_bits(grey, r)
        bl, br = bits.chunk(2, 0)
        cost = local_cost(bl, br, d0.detach(), self.offsets)
        parts = [(left - self.mean) / self.std, torch.log1p(d0.detach()) / 4.0, valid, cost]
        if self.cfg.fill_features or self.cfg.border_features:
            parts.append(row_features(d0.detach(), valid, self.cfg.fill_features, self.cfg.border_features))
        x = torch.cat(parts, 1)
        del parts, cost  # inference memory: from here on they live only inside x
        mult = 2**self.cfg.levels
        ph, pw = (-h) % mult, (-w) % mult
        if ph or pw:
            x = F.pad(x, (0, pw, 0, ph), mode="replicate")
        res, mog, f0 = self.refine(x)
        if self.head is None:
            del f0
        assert res is not None
        gamma = refined_disparity(self.cfg, d0, res[..., :h, :w], valid)
        if self.unc is not None or self.head is not None or self.cue is not None:
            # matching evidence at the answer: census cost around gamma and the size of the residual
            g = gamma.detach()
            at_gamma = torch.cat([local_cost(bl, br, g, self.offsets), torch.tanh((g - d0.detach()) / 4.0)], 1)
        if self.unc is not None:
            extra = at_gamma
            if self.cfg.unc_curve:
                gl, gr = grey.chunk(2, 0)
                extra = torch.cat([extra, cost_curve_features(gl, gr, g, max_disp, r)], 1)
            if ph or pw:
                extra = F.pad(extra, (0, pw, 0, ph), mode="replicate")
            del bits, bl, br, grey  # the census bits are not read after this (inference memory)
            extra = torch.cat([x, extra], 1)
            if self.head is None:
                del x
            if self.cue is not None:
                # the cue head reads only the branch's log variance (a detached cue, no gradient): built row
                # chunk by row chunk from the 1/2-resolution head, no full-size 4K-channel tensors
                half = self.unc(extra, mog_full=False)[1]
                assert half is not None
                mog = branch_log_variance(half, self.cfg.K, self.cfg.alpha_min, extra.shape[-2:], (h, w))
                del half
            else:
                mog = self.unc(extra)[1]
            del extra
        assert mog is not None
        mog = mog[..., :h, :w]
        if self.head is not None:
            mog = mog + self.head(torch.cat([x[..., :h, :w], f0[..., :h, :w], at_gamma], 1))
        k = self.cfg.K
        raw = None
        if self.cue is not None:
            cue_half = self._cue_mog(left, right, d0, valid, gamma, mog, at_gamma, prior_right, max_disp)
            if not torch.is_grad_enabled():
                # inference: upsample [blend logit (or a spare channel), MoG-EL] as one map and write gamma into
                # channel 0, so the full-resolution output is allocated once (no concatenation copy)
                first = cue_half[:, -1:] if self.cfg.cue_blend else torch.zeros_like(cue_half[:, :1])
                raw = F.interpolate(torch.cat([first, cue_half[:, : 4 * k]], 1), size=(h, w), mode="bilinear",
                                    align_corners=False)
                if self.cfg.cue_blend:
                    gamma = self._blend(gamma, raw[:, :1].clone(), left, right, d0, valid, prior_alt, max_disp)
                raw[:, :1] = gamma
                mog = raw[:, 1:]
            else:
                mog = F.interpolate(cue_half, size=(h, w), mode="bilinear", align_corners=False)
                if self.cfg.cue_blend:
                    mog, wl = mog[:, :-1], mog[:, -1:]
                    gamma = self._blend(gamma, wl, left, right, d0, valid, prior_alt, max_disp)
        if raw is None:
            raw = torch.cat([gamma, mog], 1)
        if self.cfg.alpha_min != 1.0:
            floored = mogel.alpha_floor_raw(mog[:, 2 * k : 3 * k], self.cfg.alpha_min)
            if torch.is_grad_enabled():
                raw = torch.cat([raw[:, : 1 + 2 * k], floored, raw[:, 1 + 3 * k :]], 1)
            else:  # inference: no second full-size copy
                raw[:, 1 + 2 * k : 1 + 3 * k] = floored
        raw = raw.permute(0, 2, 3, 1)
        return {"disp": gamma[:, 0], "prior": d0[:, 0], "mog_raw": raw}

    def _blend(self, gamma: torch.Tensor, logit: torch.Tensor, left: torch.Tensor, right: torch.Tensor,
               d0: torch.Tensor, valid: torch.Tensor, prior_alt: torch.Tensor | None, max_disp: int) -> torch.Tensor:
        """The cue head's blend ``a + sigmoid(logit) (gamma - a)`` with its other end ``a`` [N,1,H,W] as
        HybridConfig.cue_alt says."""
        if self.cfg.cue_alt == "kept":
            alt = kept_prior_fill(d0, valid)
        elif self.cfg.cue_alt == "comparator":
            if prior_alt is None:
                prior_alt = sgbm_prior(left, right, max_disp, HybridConfig())[0]  # unpadded SGBM, devkit-filled
            alt = prior_alt.to(d0.dtype)
        else:
            raise ValueError(f"cue_alt must be 'kept' or 'comparator', got {self.cfg.cue_alt!r}")
        return blend_disparity(alt, gamma, logit)

    def _cue_mog(self, left: torch.Tensor, right: torch.Tensor, d0: torch.Tensor, valid: torch.Tensor,
                 gamma: torch.Tensor, mog: torch.Tensor, at_gamma: torch.Tensor, prior_right: torch.Tensor | None,
                 max_disp: int) -> torch.Tensor:
        """The cue head's outputs at its 1/2 resolution (CueHead.half: MoG-EL raw parameters [N,4K,.,.] and,
        with ``cue_blend``, the blend logit last), from the classical cues and the branch's ``mog`` (raw
        parameters, or already its log variance [N,1,H,W])."""
        assert self.cue is not None
        if prior_right is None:
            prior_right = sgbm_right_prior(left, right, max_disp)
        if mog.shape[1] == 1:  # already the log variance (branch_log_variance)
            log_var = mog
        else:
            log_var = from_numpy_like(np.stack([mogel_maps.log_variance(m, self.cfg.K, self.cfg.alpha_min)
                                                for m in to_numpy(mog)])[:, None], mog)
        cues = cue_features(left, d0, valid, gamma.detach(), prior_right.to(left.dtype), at_gamma, log_var)
        return self.cue.half(cues)


def refined_disparity(cfg: HybridConfig, d0: torch.Tensor, res: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """The refinement's answer gamma = max(d0 + delta, 0) from its raw residual ``res`` [N,1,H,W]: delta =
    ``residual_scale * res``, bounded to +-``trusted_residual`` (tanh) where the prior is ``valid`` and to
    +-``hole_residual`` elsewhere (0 = unbounded). stereo_unc.cue_hybrid.forward is the same in numpy."""
    delta = cfg.residual_scale * res
    bound, hole = cfg.trusted_residual, cfg.hole_residual
    if bound > 0 or hole > 0:
        b_t = bound * torch.tanh(delta / bound) if bound > 0 else delta
        b_h = hole * torch.tanh(delta / hole) if hole > 0 else delta
        delta = torch.where(valid > 0.5, b_t, b_h)
    return (d0 + delta).clamp(min=0.0)


def branch_log_variance(half: torch.Tensor, k: int, alpha_min: float, size: torch.Size | tuple[int, int],
                        crop: tuple[int, int] | None = None) -> torch.Tensor:
    """The log total variance [N,1,h,w] of a head's 1/2-resolution raw output ``half`` [N,4K,H/2,W/2] after its
    bilinear upsampling to ``size`` (H, W: exactly twice the size), cropped to its top left ``crop`` (h, w; None:
    all of it): stereo_unc.mogel_maps.branch_log_variance of each image, in numpy (no gradient)."""
    size = (int(size[0]), int(size[1]))
    out = [mogel_maps.branch_log_variance(a, k, alpha_min, size, crop=crop) for a in to_numpy(half)]
    return from_numpy_like(np.stack(out)[:, None], half)


def row_features(d0: torch.Tensor, valid: torch.Tensor, fill: bool = True, border: bool = True) -> torch.Tensor:
    """The refinement's per-row inputs [N,4+3,H,W] of the prior ``d0`` and its validity ([N,1,H,W], no gradient):
    with ``fill`` the 4 hole-filling inputs, with ``border`` the 3 image-border inputs, in that order
    (stereo_unc.classical.rows, computed once in numpy on the CPU)."""
    d, v = to_numpy(d0)[:, 0], to_numpy(valid)[:, 0]
    nb = rows.row_neighbours(d, v)
    parts = ([rows.fill_inputs(nb)] if fill else []) + ([rows.border_inputs(d, nb)] if border else [])
    return from_numpy_like(np.concatenate(parts, 1), d0)


def row_fill_features(d0: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """[N,4,H,W] hole-filling inputs (stereo_unc.classical.rows.fill_inputs) of [N,1,H,W] ``d0`` and ``valid``."""
    return row_features(d0, valid, border=False)


def border_features(d0: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """[N,3,H,W] image-border inputs (stereo_unc.classical.rows.border_inputs) of [N,1,H,W] ``d0`` and ``valid``."""
    return row_features(d0, valid, fill=False)


def classical_prior(cfg: HybridConfig, left: np.ndarray, right: np.ndarray, max_disp: int) -> SGBMResult:
    """The SGBM prior of an SGBM-prior model for one uint8 RGB pair (``cfg.pad_untrusted``: the padded band's
    matches stay in ``disparity`` but are not ``valid``)."""
    from stereo_unc.classical.sgbm import model_prior

    return model_prior(left, right, max_disp, sgbm_pad=cfg.sgbm_pad, pad_untrusted=cfg.pad_untrusted,
                       pad_fill=cfg.pad_fill)


def prior_tensors(cfg: HybridConfig, left: np.ndarray, right: np.ndarray,
                  max_disp: int) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`classical_prior` as the model's ``prior_disp`` / ``prior_valid`` inputs: two float32 CPU tensors
    [1,H,W] (filled disparity, validity as 0/1)."""
    res = classical_prior(cfg, left, right, max_disp)
    return torch.from_numpy(res.disparity)[None], torch.from_numpy(res.valid.astype(np.float32))[None]


def blend_disparity(alt: torch.Tensor, gamma: torch.Tensor, logit: torch.Tensor) -> torch.Tensor:
    """``alt + sigmoid(logit) (gamma - alt)``: the cue head's choice between SGBM and the refinement."""
    return alt + torch.sigmoid(logit) * (gamma - alt)


def kept_prior_fill(d0: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """stereo_unc.classical.rows.kept_prior_fill of [N,1,H,W] ``d0`` and ``valid``: SGBM's kept matches, every other
    pixel set by the KITTI devkit's row rule. The kept matches are ``d0`` itself (its gradient passes there); the
    filled values are constants."""
    filled = from_numpy_like(rows.kept_prior_fill(to_numpy(d0), to_numpy(valid)), d0)
    return torch.where(valid > 0.5, d0, filled)


def sgbm_right_prior(left: torch.Tensor, right: torch.Tensor, max_disp: int) -> torch.Tensor:
    """SGBM's right-view disparity (stereo_unc.models.cues.right_disparity) for a batch of [N,3,H,W] RGB
    tensors in [0, 1]: [N,1,H,W], NaN where SGBM gives none."""
    from stereo_unc.models.cues import right_disparity

    out = []
    for lt, rt in zip(left, right, strict=True):
        lu = (lt.detach().permute(1, 2, 0).cpu().numpy() * 255.0).round().clip(0, 255).astype(np.uint8)
        ru = (rt.detach().permute(1, 2, 0).cpu().numpy() * 255.0).round().clip(0, 255).astype(np.uint8)
        out.append(torch.from_numpy(right_disparity(lu, ru, max_disp))[None])
    return torch.stack(out).to(left.device, left.dtype)


def sgbm_prior(left: torch.Tensor, right: torch.Tensor, max_disp: int,
               cfg: HybridConfig | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """SGBM disparity (filled) and validity for a batch of [N,3,H,W] RGB tensors in [0, 1]."""
    ds, vs = [], []
    for lt, rt in zip(left, right, strict=True):
        lu = (lt.detach().permute(1, 2, 0).cpu().numpy() * 255.0).round().clip(0, 255).astype(np.uint8)
        ru = (rt.detach().permute(1, 2, 0).cpu().numpy() * 255.0).round().clip(0, 255).astype(np.uint8)
        d, v = prior_tensors(cfg or HybridConfig(), lu, ru, max_disp)
        ds.append(d)
        vs.append(v)
    d = torch.stack(ds).to(left.device, left.dtype)
    v = torch.stack(vs).to(left.device, left.dtype)
    return d, v
