"""The one predictor behind predict, eval, profile and the FGSM attack: weights -> model -> maps.

``Predictor(weights).predict(left, right)`` takes uint8 RGB arrays [H,W,3] and returns a
:class:`Prediction` with disparity, aleatoric / epistemic uncertainty (variances, px^2), the component
map, occlusion probability (models that predict it) and a ``meta`` dict (weights, timings per stage,
disparity range used and how it was chosen, the image-level MoG-EL summary).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from stereo_unc import mogel
from stereo_unc.classical.range import (  # noqa: F401  (re-exported: the range estimate's old home)
    MIN_SIZE,
    RANGE_MIN_CONTRAST,
    RANGE_MIN_DENSITY,
    RANGE_WIDTH_FRACTION,
    RangeEstimate,
    estimate_max_disp,
    estimate_range,
    search_range,
    working_pair,
)
from stereo_unc.classical.sgbm import sgbm
from stereo_unc.cue_hybrid import forward as cue_forward
from stereo_unc.cue_hybrid import supported
from stereo_unc.errors import OptionError
from stereo_unc.inference.pipeline import is_calibrated, no_range, pipeline_for, pipeline_record
from stereo_unc.inference.prediction import (  # noqa: F401  (re-exported: their old home)
    Prediction,
    _keep_in_range,
    _summary,
    _upscale,
    check_pair,
    finish_prediction,
    guard_range,
    output_names,
)
from stereo_unc.models import api
from stereo_unc.models.cues import to_numpy
from stereo_unc.models.hybrid import prior_tensors, sgbm_prior, sgbm_right_prior
from stereo_unc.models.layout import use_channels_last
from stereo_unc.models.stacks import TorchStacks
from stereo_unc.weights import LoadedWeights, load_weights


def to_tensor(img: np.ndarray, device: torch.device | str = "cpu") -> torch.Tensor:
    """uint8 [H,W,3] -> float [1,3,H,W] in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)[None].to(device).float() / 255.0


class Predictor:
    """Loads weights once; ``predict`` runs any registered model (or SGBM) on a pair.

    ``downsample`` is STTR's attention stride; ``max_disp`` bounds the search of range-limited models
    (SGBM and the SGBM-prior hybrid) and defaults to a coarse estimate per pair.
    """

    def __init__(self, weights: str = "default", device: str = "cpu", threads: int | None = None,
                 downsample: int | None = None, amp: bool = False, loaded: LoadedWeights | None = None,
                 photometric: str | tuple[str, ...] = "auto") -> None:
        """``loaded``: already loaded weights (e.g. a model being trained) instead of resolving ``weights``.
        The steps around the network are those the weights record declares, else the family's defaults
        (stereo_unc.inference.pipeline); ``photometric``: ``auto`` (as declared), ``on`` / ``off`` (every step of
        the photometric stage / none: view matching, exposure gain, smoothing of very noisy pairs), or a tuple of
        those step names to run exactly these."""
        if device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        if device not in ("cpu", "cuda") and not device.startswith("cuda:"):
            raise OptionError(f"--device must be cpu, cuda or auto, got {device!r}")
        if device.startswith("cuda") and not torch.cuda.is_available():
            raise OptionError("--device cuda asked for, but no CUDA device is available")
        if amp and not device.startswith("cuda"):
            raise OptionError("--amp works on CUDA only")
        if threads is not None:
            if threads < 1:
                raise OptionError(f"--threads must be >= 1, got {threads}")
            torch.set_num_threads(threads)
            if cv2.getNumThreads() != threads:  # not while inference.early's SGBM may run with the same count
                cv2.setNumThreads(threads)
        t0 = time.perf_counter()
        self.loaded: LoadedWeights = loaded if loaded is not None else load_weights(weights)
        self.load_seconds = time.perf_counter() - t0
        self.device = torch.device(device)
        self.model = self.loaded.model.to(self.device) if self.loaded.model is not None else None
        self.downsample = downsample
        self.amp = amp
        self.family = "sgbm" if self.model is None else api.model_family(self.model)
        if loaded is None and self.family == "hybrid":  # weights of its own: NHWC convolutions (2x on CPU)
            use_channels_last(self.model)
        self.K = api.mog_k(self.model) if self.model is not None else None
        #: post-hoc scale of the predictive distribution fitted at export (1 = none), see mogel.rescale
        self.calibration_scale = float(getattr(getattr(self.model, "cfg", None), "calibration_scale", 1.0))
        #: with it, the per-pixel factor calibration_scale * V^calibration_power (mogel.rescale)
        self.calibration_power = float(getattr(getattr(self.model, "cfg", None), "calibration_power", 0.0))
        #: then alpha -> t alpha, beta -> t beta (heavier tails for t < 1; mogel.rescale)
        self.calibration_tail = float(getattr(getattr(self.model, "cfg", None), "calibration_tail", 1.0))
        #: and each image's scale times (texture / TEXTURE_REF)^this (stereo_unc.mogel_maps.image_scale)
        self.calibration_texture_power = float(getattr(getattr(self.model, "cfg", None), "calibration_texture_power",
                                                       0.0))
        self._texture: float | None = None  # the texture of the image under way (mogel_maps.image_texture)
        self._levels: tuple[float, ...] = ()  # interval levels of the predict() call under way
        self._interval_s = 0.0  # seconds it spent on them
        self._keep_cues = False  # predict_cues under way: the cue head's input maps are kept
        self._stacks: TorchStacks | None = None  # the conv stacks of a numpy_forward model
        self._kept: dict[str, np.ndarray] | None = None  # the maps predict_cues returns
        where = f"weights {self.loaded.source}"
        self.pipeline = pipeline_for(self.family, self.loaded.pipeline, photometric, where)
        if not self.pipeline.calibration:  # the predictive distribution as the network outputs it
            self.calibration_scale, self.calibration_power, self.calibration_tail = 1.0, 0.0, 1.0
            self.calibration_texture_power = 0.0
        from stereo_unc.novelty import ensemble_reference

        #: the record's novelty reference (stereo_unc.novelty) and the novelty of the image under way
        self._novelty_ref = ensemble_reference(self.describe(), int(getattr(getattr(self.model, "cfg", None),
                                                                            "members", 0) or 0))
        self._novelty: dict[str, Any] | None = None

    @property
    def name(self) -> str:
        return self.loaded.name

    @property
    def tile_overlap(self) -> int:
        """Rows of context computed on each side of a band when tiling (stereo_unc.inference.tiling). The hybrid
        models' U-Net reaches 1/16 resolution, so its context is wide: on Motorcycle-Q in bands of 128 rows, 48
        rows of overlap left a largest disparity difference of 5.2 px to the untiled result, 144 rows 1.0 px. A
        separate uncertainty U-Net (``unc_branch``) reads the refinement's output, so its context adds to the
        refinement's (192 rows: 0.8 px, epistemic within 22 % on 99 % of pixels). STTR: the default."""
        from stereo_unc.inference.tiling import DEFAULT_OVERLAP

        if self.family != "hybrid":
            return DEFAULT_OVERLAP
        return 192 if getattr(self.model.cfg, "unc_branch", False) else 144

    @property
    def has_sgbm_prior(self) -> bool:
        """Whether the model takes a classical SGBM prior as input (hybrid-sgbm family)."""
        return self.family == "hybrid" and getattr(self.model.cfg, "prior", None) == "sgbm"

    @property
    def needs_comparator(self) -> bool:
        """Whether the model's blend falls back to the plain comparator (HybridConfig.cue_alt "comparator")."""
        cfg = getattr(self.model, "cfg", None)
        return bool(getattr(cfg, "cue_blend", False)) and getattr(cfg, "cue_alt", "kept") == "comparator"

    def prior_for(self, left: np.ndarray, right: np.ndarray, md: int,
                  given: tuple[np.ndarray, np.ndarray, int] | None = None) -> tuple[torch.Tensor, ...]:
        """The model's classical prior for one uint8 pair, as [1,1,H,W] tensors on the device: SGBM's filled
        disparity and validity, for a cue head (``cue_head``) SGBM's right-view disparity, and where the blend
        falls back to the comparator (:attr:`needs_comparator`) the comparator's disparity: SGBM on ``given``
        (the pair as given, before the exposure gain, and its own range; default ``left``, ``right``, ``md``),
        unpadded, devkit-filled, i.e. what ``--weights sgbm`` outputs."""
        d, v = prior_tensors(self.model.cfg, left, right, md)
        out = [d[None], v[None]]
        if getattr(self.model.cfg, "cue_head", False):
            from stereo_unc.models.cues import right_disparity

            out.append(torch.from_numpy(right_disparity(left, right, md))[None, None])
            if self.needs_comparator:
                l0, r0, md0 = given if given is not None else (left, right, md)
                out.append(torch.from_numpy(sgbm(l0, r0, md0).disparity)[None, None])
        return tuple(t.to(self.device) for t in out)

    def _given(self, l0: np.ndarray, r0: np.ndarray, left: np.ndarray, right: np.ndarray, md: int,
               max_disp: int | None, sx: float) -> tuple[np.ndarray, np.ndarray, int] | None:
        """The comparator's inputs (:meth:`prior_for`): the pair before the photometric steps and its own range
        (the same range when no step changed the pair); None when the model does not need them."""
        if self.model is None or not self.needs_comparator:
            return None
        same = l0 is left and r0 is right
        return l0, r0, md if same else self._range(l0, r0, max_disp, sx, {})

    @property
    def has_uncertainty(self) -> bool:
        """MoG-EL heads, or SGBM's left-right check (a ranking map, no predictive distribution)."""
        return bool(self.K) or self.family == "sgbm"

    def describe(self) -> dict[str, Any]:
        return {"weights": self.loaded.source, "name": self.loaded.name, "sha256": self.loaded.sha256,
                "family": self.family, "K": self.K, "device": str(self.device),
                **({"calibration_scale": self.calibration_scale, "calibration_power": self.calibration_power,
                    "calibration_tail": self.calibration_tail,
                    "calibration_texture_power": self.calibration_texture_power} if self.K else {}),
                **self.loaded.info,
                "runtime": "torch"}

    @property
    def calibrated(self) -> bool:
        """Whether the predictive distribution is rescaled (a calibration other than the identity)."""
        return bool(self.K) and is_calibrated(self.calibration_scale, self.calibration_power, self.calibration_tail,
                                              self.calibration_texture_power)

    def _image_terms(self, left: np.ndarray) -> None:
        """The per-image terms of uint8 working left view ``left``: its texture (the calibration's factor,
        stereo_unc.mogel_maps.image_scale) and its novelty (stereo_unc.novelty), where the weights use them."""
        from stereo_unc.mogel_maps import image_texture
        from stereo_unc.novelty import image_novelty

        if self.calibration_texture_power != 0.0:
            self._texture = image_texture(left)
        self._novelty = None if self._novelty_ref is None else image_novelty(left, self._novelty_ref)

    def _image_scale(self) -> float:
        """The calibration scale of the image under way (stereo_unc.mogel_maps.image_scale of its texture)."""
        from stereo_unc.mogel_maps import image_scale

        return image_scale(self.calibration_scale, getattr(self, "calibration_texture_power", 0.0),
                           getattr(self, "_texture", None))

    @staticmethod
    def _check(left: np.ndarray, right: np.ndarray) -> None:
        check_pair(left, right)

    def forward(self, left_t: torch.Tensor, right_t: torch.Tensor, max_disp: int,
                prior: tuple[torch.Tensor, ...] | None = None) -> dict[str, torch.Tensor]:
        """Differentiable forward on [N,3,H,W] tensors in [0, 1] (used by the FGSM attack). ``prior``: the
        tensors of :meth:`prior_for`."""
        assert self.model is not None
        kw: dict[str, Any] = {"max_disp": max_disp, "downsample": self.downsample}
        if prior is not None:
            kw["prior_disp"], kw["prior_valid"] = prior[0], prior[1]
            if len(prior) > 2:
                kw["prior_right"] = prior[2]
            if len(prior) > 3:
                kw["prior_alt"] = prior[3]
        if self.numpy_forward and not torch.is_grad_enabled():
            return self._cue_forward(left_t, right_t, max_disp, prior)
        with torch.autocast("cuda", enabled=self.amp and self.device.type == "cuda"):
            return api.forward(self.model, left_t, right_t, **kw)

    @property
    def numpy_forward(self) -> bool:
        """Whether inference runs stereo_unc.cue_hybrid.forward (a cue-head hybrid it implements): the numpy
        forward of the lite runtime, with this model's conv stacks run by torch."""
        if self._stacks is None and self.family == "hybrid" and supported(self.model.cfg.to_dict()):
            self._stacks = TorchStacks(self.model)
        return self._stacks is not None

    def _cue_forward(self, left_t: torch.Tensor, right_t: torch.Tensor, max_disp: int,
                     prior: tuple[torch.Tensor, ...] | None) -> dict[str, torch.Tensor]:
        """:meth:`forward` without gradients of a cue-head hybrid: stereo_unc.cue_hybrid.forward on each pair of the
        batch, its outputs (``disp``, ``prior``, ``mog_half`` at 1/2 resolution, with predict_cues ``cues``) as
        CPU tensors [N,...]."""
        if prior is None:
            prior = sgbm_prior(left_t, right_t, max_disp, self.model.cfg)
        if len(prior) < 3:  # SGBM's right-view disparity, which the cue maps read
            prior = (*prior[:2], sgbm_right_prior(left_t, right_t, max_disp))
        d0, valid, d_right = (to_numpy(t) for t in prior[:3])
        lf, rf = to_numpy(left_t), to_numpy(right_t)
        outs = [cue_forward(self.model.cfg, self._stacks, lf[i], rf[i], d0[i, 0], valid[i, 0], d_right[i, 0],
                            keep_cues=self._keep_cues) for i in range(lf.shape[0])]
        return {k: torch.from_numpy(np.stack([o[k] for o in outs])) for k in outs[0]}

    def predict(self, left: np.ndarray, right: np.ndarray, max_disp: int | None = None, scale: float = 1.0,
                keep_params: bool = False, tile_rows: int | None = None,
                tile_overlap: int | None = None, intervals: tuple[float, ...] = ()) -> Prediction:
        """Disparity and uncertainty for one pair (uint8 RGB [H,W,3]).

        ``tile_rows``: run the network on full-width bands of this many rows (plus ``tile_overlap`` rows of
        context on each side, default :attr:`tile_overlap`) and blend them (stereo_unc.inference.tiling), to
        bound memory on large images. ``intervals``: levels (0-1) whose central predictive interval half-widths
        go into ``Prediction.intervals`` (stereo_unc.inference.intervals; MoG-EL weights only, several seconds
        per level at 741x497 on 2 cores)."""
        if intervals:
            from stereo_unc.inference.intervals import check_levels

            intervals = check_levels(intervals)
            if not self.K:
                raise OptionError(f"--interval needs MoG-EL weights (a predictive distribution); "
                                  f"{self.loaded.name} has none")
        self._levels = tuple(intervals)
        try:
            return self._predict(left, right, max_disp, scale, keep_params, tile_rows, tile_overlap)
        finally:
            self._levels = ()

    def predict_cues(self, left: np.ndarray, right: np.ndarray,
                     max_disp: int | None = None) -> tuple[Prediction, dict[str, np.ndarray]]:
        """:meth:`predict` of a cue-head hybrid (untiled), with the maps its network read, float32 at the working
        size: ``cues``, the cue head's input maps [C,H,W] (what stereo_unc.training.cue_fit caches to fit a
        head); ``prior``, the SGBM prior [H,W]; ``refine_in``, the refinement U-Net's input maps [C',H,W]
        (stereo_unc.training.adapt_refine)."""
        if self.model is None or getattr(self.model, "cue", None) is None:
            raise OptionError(f"weights {self.loaded.name} have no cue head: no cue maps to keep")
        self._keep_cues = True
        try:
            pred = self.predict(left, right, max_disp=max_disp)
            kept = self._kept
        finally:
            self._keep_cues, self._kept = False, None
        if kept is None:
            raise OptionError(f"weights {self.loaded.name} ran no cue-head forward: no cue maps to keep")
        return pred, kept

    def _predict(self, left: np.ndarray, right: np.ndarray, max_disp: int | None, scale: float,
                 keep_params: bool, tile_rows: int | None, tile_overlap: int | None) -> Prediction:
        self._check(left, right)
        if not (0.05 <= scale <= 1.0):
            raise OptionError(f"--scale must be in [0.05, 1], got {scale}")
        timings: dict[str, float] = {}
        t_all = time.perf_counter()
        H, W = left.shape[:2]
        meta: dict[str, Any] = {"input_size": [W, H], "scale": scale}
        left, right = working_pair(left, right, scale)
        h, w = left.shape[:2]
        sx = W / w
        t = time.perf_counter()
        l0, r0 = left, right
        left, right = self._photometric(left, right, meta)
        md = self._range(left, right, max_disp, sx, meta)
        given = self._given(l0, r0, left, right, md, max_disp, sx)
        timings["range"] = time.perf_counter() - t
        pred = self._run(left, right, md, keep_params, timings, tile_rows, tile_overlap=tile_overlap, given=given)
        return finish_prediction(pred, md, meta, (W, H), sx if scale != 1.0 else 1.0, timings, t_all,
                                 self.describe(), self._pipeline_record(max_disp))

    def _photometric(self, left: np.ndarray, right: np.ndarray,
                     meta: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        """The photometric stage's steps that the pipeline declares (stereo_unc.classical.photometric), each noted
        in ``meta``."""
        from stereo_unc.classical.photometric import prepare_pair

        return prepare_pair(left, right, meta, steps=self.pipeline.photometric)

    def _range(self, left: np.ndarray, right: np.ndarray, max_disp: int | None, sx: float,
               meta: dict[str, Any]) -> int | None:
        """The disparity search range (levels at the working size) and where it came from (into ``meta``):
        stereo_unc.classical.range.search_range; None where the pipeline runs no range pass and none is given
        (the network searches its own range)."""
        if max_disp is None and self.pipeline.range == "none":
            return no_range(meta)
        return search_range(left, right, max_disp, sx, meta)

    def _pipeline_record(self, max_disp: int | None) -> dict[str, Any]:
        """The sidecar's ``pipeline`` entry for a call with this ``max_disp`` (stereo_unc.inference.pipeline)."""
        return pipeline_record(self.pipeline, max_disp, variances=bool(self.K), calibrated=self.calibrated)

    @torch.no_grad()
    def predict_tensors(self, left_t: torch.Tensor, right_t: torch.Tensor, max_disp: int,
                        prior: tuple[torch.Tensor, ...] | None = None,
                        keep_params: bool = True) -> Prediction:
        """A :class:`Prediction` for float tensors [1,3,H,W] in [0, 1] (e.g. adversarial images that are not
        uint8), built by the same maps -> moments -> summary path as :meth:`predict`."""
        out = self.forward(left_t, right_t, max_disp, prior)
        if self.calibration_texture_power != 0.0 or self._novelty_ref is not None:  # per-image terms, of the uint8
            self._image_terms((left_t[0].permute(1, 2, 0).clamp(0, 1) * 255).round().byte().cpu().numpy())
        return self._run(None, None, max_disp, keep_params, {}, batched=(out, 0))  # type: ignore[arg-type]

    @torch.no_grad()
    def predict_many(self, lefts: list[np.ndarray], rights: list[np.ndarray],
                     max_disp: int | None = None) -> list[Prediction]:
        """Several pairs of one size through the network as one batch (``--batch``); equal to predicting each
        alone (the models normalise per pair). Pairs of different sizes, or SGBM, run one by one."""
        for left, right in zip(lefts, rights, strict=True):
            self._check(left, right)
        same = len({a.shape for a in lefts}) == 1
        if self.model is None or len(lefts) < 2 or not same:
            return [self.predict(a, b, max_disp=max_disp) for a, b in zip(lefts, rights, strict=True)]
        t_all = time.perf_counter()
        metas, mds, priors = [], [], []
        t_sgbm = 0.0
        lefts, rights = list(lefts), list(rights)
        for i, (left, right) in enumerate(zip(lefts, rights, strict=True)):
            meta: dict[str, Any] = {"input_size": [left.shape[1], left.shape[0]], "scale": 1.0}
            l0, r0 = left, right
            left, right = self._photometric(left, right, meta)
            lefts[i], rights[i] = left, right
            mds.append(self._range(left, right, max_disp, 1.0, meta))
            metas.append(meta)
            if self.has_sgbm_prior:
                t = time.perf_counter()
                given = self._given(l0, r0, left, right, mds[-1], max_disp, 1.0)
                priors.append(self.prior_for(left, right, mds[-1], given))
                t_sgbm += time.perf_counter() - t
        lt = torch.cat([to_tensor(a, self.device) for a in lefts])
        rt = torch.cat([to_tensor(b, self.device) for b in rights])
        prior = None
        if priors:
            prior = tuple(torch.cat([p[j] for p in priors]) for j in range(len(priors[0])))
        t = time.perf_counter()
        out = self.forward(lt, rt, max(mds) if mds[0] is not None else None, prior)
        t_net = time.perf_counter() - t
        n = len(lefts)
        preds = []
        from stereo_unc.inference.components import relabel_components

        for i in range(n):
            timings = {"sgbm": t_sgbm / n, "network": t_net / n} if priors else {"network": t_net / n}
            pred = self._run(lefts[i], rights[i], mds[i], False, timings, batched=(out, i))
            pred.meta.update(metas[i])
            pipe = self._pipeline_record(max_disp)
            guard_range(pred, mds[i], metas[i], variances=bool(self.K), steps=pipe["steps"])  # as for one pair
            relabel_components(pred, self.describe())  # as finish_prediction does for one pair
            pred.meta["pipeline"] = pipe
            pred.meta["batch"] = {"size": n, "index": i, "note": "stage times are the batch's divided by its size"}
            timings["total"] = (time.perf_counter() - t_all) / n
            pred.meta["timings_s"] = {k: round(v, 4) for k, v in timings.items()}
            pred.meta["predictor"] = self.describe()
            preds.append(pred)
        return preds

    @torch.no_grad()
    def _band_maps(self, lt: torch.Tensor, rt: torch.Tensor, md: int,
                   prior: tuple[torch.Tensor, ...] | None, core: tuple[int, int] | None,
                   keep_params: bool, sums: dict[str, np.ndarray],
                   out: dict[str, torch.Tensor] | None = None, index: int = 0) -> dict[str, np.ndarray]:
        """Network + moments on one band (or the whole image). Fills ``sums`` with the sums over the ``core``
        rows that the image-level summary needs (pi_k, per-component uncertainties, entropy). ``out``: an
        already computed batch output, of which item ``index`` is used (``predict_many``)."""
        if out is None:
            out = self.forward(lt, rt, md, prior)
        i = index
        maps: dict[str, np.ndarray] = {"disparity": out["disp"][i].float().cpu().numpy()}
        if "cues" in out:  # predict_cues: the maps the network read on this (untiled) image
            self._kept = {n: out[n][i].float().cpu().numpy() for n in ("cues", "prior", "refine_in") if n in out}
        if "occ" in out:
            maps["occlusion"] = out["occ"][i].float().cpu().numpy()
        if self.K and "mog_half" in out:  # a cue-head hybrid: parameters at 1/2 resolution (mog_half)
            from stereo_unc.classical.resample import bilinear_rows

            half = out["mog_half"][i : i + 1].float()
            half_np = np.ascontiguousarray(half[0].cpu().numpy())
            h, w = maps["disparity"].shape
            alpha_min = float(self.model.cfg.alpha_min)
            maps.update(self._moment_maps(lambda r0, r1: bilinear_rows(half_np, (h, w), r0, r1), h, w, core, sums,
                                          alpha_min))
            if "ens_var" in out:  # a refinement ensemble: the total split by the members' disagreement
                from stereo_unc.mogel_maps import ensemble_split
                from stereo_unc.novelty import novelty_value

                maps.update(ensemble_split(maps["aleatoric"], maps["epistemic"], out["ens_var"][i].numpy(),
                                           novelty_value(self._novelty)))
            if keep_params or self._levels:
                full = F.interpolate(half, size=(h, w), mode="bilinear", align_corners=False)
                k = self.K
                full[:, 2 * k : 3 * k] = mogel.alpha_floor_raw(full[:, 2 * k : 3 * k], alpha_min)
                self._keep_raw(maps, torch.cat([out["disp"][i : i + 1, None].float(), full], 1)[0].permute(1, 2, 0),
                               keep_params)
        elif self.K and "mog_raw" in out:
            raw = out["mog_raw"][i].float()
            chw = raw.permute(2, 0, 1)[1:].cpu().numpy()
            maps.update(self._moment_maps(lambda r0, r1: np.ascontiguousarray(chw[:, r0:r1]), raw.shape[0],
                                          raw.shape[1], core, sums))
            self._keep_raw(maps, raw, keep_params)
        return maps

    def _keep_raw(self, maps: dict[str, np.ndarray], raw: torch.Tensor, keep_params: bool) -> None:
        """From one band's raw MoG-EL output [H,W,1+4K]: the interval half-width maps ``halfwidth:LEVEL`` that
        ``predict(intervals=...)`` asked for (stereo_unc.inference.intervals), and with ``keep_params`` the raw
        output itself (``_raw``, activated in :meth:`_finish`)."""
        if self._levels:
            from stereo_unc.inference.intervals import half_widths

            t = time.perf_counter()
            hw = half_widths(raw.cpu(), self.K, self._levels, self._image_scale(), self.calibration_power,
                             self.calibration_tail)
            maps.update({f"halfwidth:{k}": v for k, v in hw.items()})
            self._interval_s += time.perf_counter() - t
        if keep_params:
            maps["_raw"] = raw.cpu().numpy()

    def _moment_maps(self, rows: Callable[[int, int], np.ndarray], h: int, w: int, core: tuple[int, int] | None,
                     sums: dict[str, np.ndarray], alpha_min: float = 1.0) -> dict[str, np.ndarray]:
        """Aleatoric, epistemic and component maps of one image [H,W] and the summary's sums over the ``core`` rows:
        stereo_unc.mogel_maps.moment_maps (the one implementation both runtimes run) with this predictor's
        calibration. ``rows(r0, r1)``: the raw MoG-EL parameters of those rows, [4K,r1-r0,W] float32;
        ``alpha_min``: the alpha floor still to apply (1 where the model applied it)."""
        from stereo_unc.mogel_maps import moment_maps

        return moment_maps(rows, h, w, self.K, core, sums, self._image_scale(), self.calibration_power,
                           alpha_min, self.calibration_tail)

    def _run(self, left: np.ndarray, right: np.ndarray, md: int, keep_params: bool,
             timings: dict[str, float], tile_rows: int | None = None,
             batched: tuple[dict[str, torch.Tensor], int] | None = None,
             tile_overlap: int | None = None,
             given: tuple[np.ndarray, np.ndarray, int] | None = None) -> Prediction:
        t = time.perf_counter()
        if left is not None:
            self._image_terms(left)  # of the working left view
        if batched is not None:  # predict_many already ran the network on the whole batch
            band_sums: list[dict[str, np.ndarray]] = [{}]
            maps = self._band_maps(None, None, md, None, None, keep_params, band_sums[0],  # type: ignore[arg-type]
                                   out=batched[0], index=batched[1])
            return self._finish(maps, band_sums, {}, keep_params, timings, t)
        if self.model is None:
            return self._sgbm(left, right, md, timings, t)
        lt, rt = to_tensor(left, self.device), to_tensor(right, self.device)
        prior = None
        if self.has_sgbm_prior:
            prior = self.prior_for(left, right, md, given)
            timings["sgbm"] = time.perf_counter() - t
            t = time.perf_counter()
        from stereo_unc.inference.tiling import maps_maybe_banded

        band_sums: list[dict[str, np.ndarray]] = []

        def rows(y0: int, y1: int, core: tuple[int, int] | None) -> dict[str, np.ndarray]:
            pr = None if prior is None else tuple(p[..., y0:y1, :] for p in prior)
            band_sums.append({})
            return self._band_maps(lt[..., y0:y1, :], rt[..., y0:y1, :], md, pr, core, keep_params, band_sums[-1])

        ov = self.tile_overlap if tile_overlap is None else tile_overlap
        self._interval_s = 0.0
        maps, meta, _ = maps_maybe_banded(rows, left.shape[0], tile_rows, ov, discrete=("components", "_raw"))
        timings["network"] = time.perf_counter() - t - self._interval_s
        if self._levels:
            timings["intervals"] = self._interval_s
        return self._finish(maps, band_sums, meta, keep_params, timings, time.perf_counter())

    def _sgbm(self, left: np.ndarray, right: np.ndarray, md: int, timings: dict[str, float], t: float) -> Prediction:
        """The classical comparator with its left-right-check uncertainty (stereo_unc.models.cues)."""
        from stereo_unc.models.cues import right_disparity, sgbm_lr_confidence

        res = sgbm(left, right, md, pad_left=bool(self.loaded.info.get("pad_left", False)))
        timings["sgbm"] = time.perf_counter() - t
        t = time.perf_counter()
        u = sgbm_lr_confidence(res.raw, right_disparity(left, right, md))
        timings["lr_check"] = time.perf_counter() - t
        return Prediction(disparity=res.disparity, valid=res.valid, aleatoric=u, epistemic=np.zeros_like(u),
                          meta={"outputs": ["disparity", "aleatoric", "epistemic"],
                                "uncertainty": "left-right check: |d_L(x) - d_R(x - d_L(x))|^2 (px^2), SGBM holes "
                                               "and matches without a right-view value above every kept match",
                                "notes": ["SGBM's uncertainty is its left-right check, a ranking measure in the "
                                          "aleatoric map (epistemic is 0): not a calibrated variance, no "
                                          "predictive distribution"]})

    def _finish(self, maps: dict[str, np.ndarray], band_sums: list[dict[str, np.ndarray]], meta: dict[str, Any],
                keep_params: bool, timings: dict[str, float], t: float) -> Prediction:
        """Maps -> Prediction with the image-level summary and notes."""
        pred = Prediction(disparity=maps["disparity"], occlusion=maps.get("occlusion"),
                          aleatoric=maps.get("aleatoric"), epistemic=maps.get("epistemic"),
                          components=maps.get("components"), meta=meta,
                          mogel_aleatoric=maps.get("mogel_aleatoric"), mogel_epistemic=maps.get("mogel_epistemic"),
                          intervals={k.split(":", 1)[1]: v for k, v in maps.items() if k.startswith("halfwidth:")})
        notes = [] if "occlusion" in maps else ["this model predicts no occlusion"]
        if pred.aleatoric is not None:
            pred.meta["summary"] = _summary(band_sums)
            if keep_params and maps.get("_raw") is not None:
                pred.params = mogel.rescale(
                    mogel.activate(torch.from_numpy(np.ascontiguousarray(maps["_raw"])).float(), self.K),
                    self._image_scale(), self.calibration_power, self.calibration_tail)
            if self.calibration_texture_power != 0.0:
                pred.meta["calibration_image"] = {"texture": round(float(self._texture or 0.0), 4),
                                                  "scale": round(self._image_scale(), 6)}
            if self._novelty is not None:
                pred.meta["novelty"] = self._novelty
        else:
            notes.append("no MoG-EL heads in these weights: no uncertainty outputs")
        timings["moments"] = time.perf_counter() - t
        pred.meta["outputs"] = output_names(pred)
        pred.meta["notes"] = notes
        return pred
