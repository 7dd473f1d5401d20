"""``LitePredictor``: the torch-free twin of stereo_unc.inference.predictor.Predictor for weights with lite graphs.

``LitePredictor(weights).predict(left, right)`` returns the same :class:`~stereo_unc.inference.prediction.Prediction`
(disparity, aleatoric / epistemic variances, components; the same ``meta`` keys, with ``meta["predictor"]["runtime"]
= "lite"``) as ``Predictor.predict`` does for the same weights, to float rounding: the same range pass, exposure gain,
SGBM prior (stereo_unc.inference.*, taking results the early thread computed ahead), the forward of
stereo_unc.lite.model, the row-chunked moments of stereo_unc.mogel_maps, the range guard, the summary and, with
``tile_rows``, the same row bands (stereo_unc.inference.tiling).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from stereo_unc.calibration_args import check_calibration
from stereo_unc.classical.census import to_float
from stereo_unc.classical.range import search_range, working_pair
from stereo_unc.classical.resample import bilinear_rows
from stereo_unc.classical.sgbm import model_prior, right_disparity
from stereo_unc.errors import OptionError, WeightsError
from stereo_unc.inference.pipeline import is_calibrated, pipeline_for, pipeline_record
from stereo_unc.inference.prediction import Prediction, _summary, check_pair, finish_prediction, output_names
from stereo_unc.inference.tiling import maps_maybe_banded
from stereo_unc.lite.graphs import lite_spec, verify_graphs
from stereo_unc.lite.model import LiteHybrid
from stereo_unc.mogel_maps import ensemble_split, image_scale, image_texture, moment_maps
from stereo_unc.novelty import ensemble_reference, image_novelty, novelty_value


class LitePredictor:
    """Loads a record's lite graphs once (sha256-checked); ``predict`` runs a pair (see the module docstring)."""

    family = "hybrid"
    #: which predictor this is (stereo_unc.inference.memory_plan.estimate_memory sizes the lite runtime's bands by it)
    runtime = "lite"

    def __init__(self, weights: str = "default", device: str = "cpu", threads: int | None = None,
                 downsample: int | None = None, amp: bool = False,
                 photometric: str | tuple[str, ...] = "auto") -> None:
        import cv2

        from stereo_unc.weights import get_record

        if device != "cpu":
            raise OptionError(f"the lite runtime runs on the CPU only, got --device {device} (use --runtime torch)")
        if amp:
            raise OptionError("--amp works on CUDA only")
        if threads is not None:
            if threads < 1:
                raise OptionError(f"--threads must be >= 1, got {threads}")
            if cv2.getNumThreads() != threads:  # not while inference.early's SGBM may run with the same count
                cv2.setNumThreads(threads)
        t0 = time.perf_counter()
        self.record = get_record(weights)
        spec = lite_spec(self.record) if self.record.kind == "network" else None
        if spec is None:
            raise WeightsError(f"weights {self.record.name!r} have no lite graphs (use --runtime torch)")
        self.model = LiteHybrid(spec.config, verify_graphs(self.record, spec))
        self.load_seconds = time.perf_counter() - t0
        self.device = "cpu"
        self.downsample = downsample
        cfg = self.model.cfg
        self.K = int(cfg.K)
        #: the calibration of stereo_unc.mogel.rescale (and the tail factor, see stereo_unc.mogel_maps)
        self.calibration_scale = float(getattr(cfg, "calibration_scale", 1.0))
        self.calibration_power = float(getattr(cfg, "calibration_power", 0.0))
        self.calibration_tail = float(getattr(cfg, "calibration_tail", 1.0))
        check_calibration(self.calibration_scale, self.calibration_power, self.calibration_tail)
        #: each image's scale times (texture / TEXTURE_REF)^this (stereo_unc.mogel_maps.image_scale)
        self.calibration_texture_power = float(getattr(cfg, "calibration_texture_power", 0.0))
        self._texture: float | None = None  # the texture of the image under way (mogel_maps.image_texture)
        self.pipeline = pipeline_for("hybrid", self.record.data.get("pipeline"), photometric,
                                     f"weights {self.record.name}")
        if not self.pipeline.calibration:
            self.calibration_scale, self.calibration_power, self.calibration_tail = 1.0, 0.0, 1.0
            self.calibration_texture_power = 0.0
        #: the record's novelty reference (stereo_unc.novelty) and the novelty of the image under way
        self._novelty_ref = ensemble_reference(self.describe(), int(getattr(cfg, "members", 0) or 0),
                                               self.record)
        self._novelty: dict[str, Any] | None = None

    @property
    def name(self) -> str:
        return self.record.name

    @property
    def tile_overlap(self) -> int:
        """Rows of context per band side when tiling (Predictor.tile_overlap)."""
        return 192 if getattr(self.model.cfg, "unc_branch", False) else 144

    has_sgbm_prior = True
    has_uncertainty = True

    def describe(self) -> dict[str, Any]:
        """The sidecar's ``weights`` record: Predictor.describe's keys, ``runtime`` "lite"."""
        return {"weights": self.record.name, "name": self.record.name, "sha256": self.record.sha256,
                "family": self.family, "K": self.K, "device": self.device,
                "calibration_scale": self.calibration_scale, "calibration_power": self.calibration_power,
                "calibration_tail": self.calibration_tail,
                "calibration_texture_power": self.calibration_texture_power, "format": "record", "runtime": "lite"}

    def _image_scale(self) -> float:
        """The calibration scale of the image under way (stereo_unc.mogel_maps.image_scale of its texture)."""
        return image_scale(self.calibration_scale, self.calibration_texture_power, self._texture)

    def predict(self, left: np.ndarray, right: np.ndarray, max_disp: int | None = None, scale: float = 1.0,
                keep_params: bool = False, tile_rows: int | None = None,
                tile_overlap: int | None = None, intervals: tuple[float, ...] = ()) -> Prediction:
        """Disparity and uncertainty for one uint8 RGB pair (Predictor.predict; ``keep_params`` and ``intervals``
        are torch-only)."""
        check_pair(left, right)
        if keep_params:
            raise OptionError("keep_params (the MoG-EL parameters as torch tensors) needs the torch runtime")
        if intervals:
            raise OptionError("--interval needs the torch runtime (use --runtime torch or auto)")
        if not (0.05 <= scale <= 1.0):
            raise OptionError(f"--scale must be in [0.05, 1], got {scale}")
        timings: dict[str, float] = {}
        t_all = time.perf_counter()
        H, W = left.shape[:2]  # noqa: N806
        meta: dict[str, Any] = {"input_size": [W, H], "scale": scale}
        left, right = working_pair(left, right, scale)
        sx = W / left.shape[1]
        t = time.perf_counter()
        from stereo_unc.classical.photometric import prepare_pair

        left, right = prepare_pair(left, right, meta, steps=self.pipeline.photometric)
        if self.calibration_texture_power != 0.0:
            self._texture = image_texture(left)  # the working left view: the calibration's per-image factor
        self._novelty = None if self._novelty_ref is None else image_novelty(left, self._novelty_ref)
        md = search_range(left, right, max_disp, sx, meta)  # the hybrid needs a range: its pipelines estimate one
        timings["range"] = time.perf_counter() - t
        pred = self._run(left, right, md, timings, tile_rows, tile_overlap)
        calibrated = is_calibrated(self.calibration_scale, self.calibration_power, self.calibration_tail,
                                   self.calibration_texture_power)
        return finish_prediction(pred, md, meta, (W, H), sx if scale != 1.0 else 1.0, timings, t_all,
                                 self.describe(), pipeline_record(self.pipeline, max_disp, calibrated=calibrated))

    def predict_many(self, lefts: list[np.ndarray], rights: list[np.ndarray],
                     max_disp: int | None = None) -> list[Prediction]:
        """One pair at a time (the lite runtime has no batched pass; each result equals a batched one)."""
        for left, right in zip(lefts, rights, strict=True):
            check_pair(left, right)
        return [self.predict(a, b, max_disp=max_disp) for a, b in zip(lefts, rights, strict=True)]

    def _run(self, left: np.ndarray, right: np.ndarray, md: int, timings: dict[str, float],
             tile_rows: int | None, tile_overlap: int | None) -> Prediction:
        """Prior, forward and moments (whole image or row bands); Predictor._run + _finish."""
        cfg = self.model.cfg
        t = time.perf_counter()
        res = model_prior(left, right, md, sgbm_pad=bool(cfg.sgbm_pad), pad_untrusted=bool(cfg.pad_untrusted),
                          pad_fill=str(getattr(cfg, "pad_fill", "black")))
        d_right = right_disparity(left, right, md)
        timings["sgbm"] = time.perf_counter() - t
        t = time.perf_counter()
        lf, rf = to_float(left), to_float(right)
        d0, valid = res.disparity, res.valid.astype(np.float32)
        band_sums: list[dict[str, np.ndarray]] = []

        def rows(y0: int, y1: int, core: tuple[int, int] | None) -> dict[str, np.ndarray]:
            band_sums.append({})
            return self._band_maps(lf[:, y0:y1], rf[:, y0:y1], d0[y0:y1], valid[y0:y1], d_right[y0:y1], core,
                                   band_sums[-1])

        ov = self.tile_overlap if tile_overlap is None else tile_overlap
        maps, meta, _ = maps_maybe_banded(rows, left.shape[0], tile_rows, ov)
        timings["network"] = time.perf_counter() - t
        t = time.perf_counter()
        pred = Prediction(disparity=maps["disparity"], aleatoric=maps["aleatoric"], epistemic=maps["epistemic"],
                          components=maps["components"], meta=meta, mogel_aleatoric=maps.get("mogel_aleatoric"),
                          mogel_epistemic=maps.get("mogel_epistemic"))
        pred.meta["summary"] = _summary(band_sums)
        if self.calibration_texture_power != 0.0:
            pred.meta["calibration_image"] = {"texture": round(float(self._texture or 0.0), 4),
                                              "scale": round(self._image_scale(), 6)}
        if self._novelty is not None:
            pred.meta["novelty"] = self._novelty
        timings["moments"] = time.perf_counter() - t
        pred.meta["outputs"] = output_names(pred)
        pred.meta["notes"] = ["this model predicts no occlusion"]
        return pred

    def _band_maps(self, lf: np.ndarray, rf: np.ndarray, d0: np.ndarray, valid: np.ndarray, d_right: np.ndarray,
                   core: tuple[int, int] | None, sums: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Forward + moments of one band (or the whole image); Predictor._band_maps for a cue-head hybrid."""
        out = self.model.forward(np.ascontiguousarray(lf), np.ascontiguousarray(rf), np.ascontiguousarray(d0),
                                 np.ascontiguousarray(valid), np.ascontiguousarray(d_right))
        half = out["mog_half"]
        h, w = out["disp"].shape
        maps: dict[str, np.ndarray] = {"disparity": out["disp"]}
        maps.update(moment_maps(lambda r0, r1: bilinear_rows(half, (h, w), r0, r1), h, w, self.K, core, sums,
                                self._image_scale(), self.calibration_power, float(self.model.cfg.alpha_min),
                                self.calibration_tail))
        if "ens_var" in out:  # a refinement ensemble: the total split by the members' disagreement
            maps.update(ensemble_split(maps["aleatoric"], maps["epistemic"], out["ens_var"],
                                       novelty_value(self._novelty)))
        return maps
