"""``stereo-unc predict`` as a library function: pairs in, files and one record per pair out."""

from __future__ import annotations

import dataclasses
import glob
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from stereo_unc._version import __version__
from stereo_unc.classical.range import MIN_SIZE
from stereo_unc.errors import InvalidInputError, OptionError, SizeMismatchError, StereoUncError
from stereo_unc.inference.memory_plan import check_memory, image_size
from stereo_unc.inference.options import PredictOptions
from stereo_unc.inference.prediction import Prediction
from stereo_unc.inference.tiling import TilePlan
from stereo_unc.io.calib import Calib, read_calib
from stereo_unc.io.images import read_pair
from stereo_unc.io.writers import PairOutputs, outputs_complete, plan_outputs, sidecar_path, write_pair_outputs

if TYPE_CHECKING:  # the interface both runtimes meet (this module imports neither runtime, nor torch)
    from stereo_unc.inference.protocol import StereoPredictor

#: the predictor's ``meta`` entries copied into the sidecar as they are: the steps that ran (``pipeline``, as the
#: weights record declares them: stereo_unc.inference.pipeline), the range decision (``decision``,
#: ``doubt``), the matching of very differently exposed views, the exposure gain, the smoothing of very noisy pairs,
#: the range guard's clamped / flagged pixels and the variance bound
SIDECAR_GUARDS = ("pipeline", "range", "view_match", "exposure", "denoise", "range_guard", "variance_bound",
                  "components")


def check_sizes(pairs: list[tuple[Path, Path]]) -> None:
    """Every left/right pair has equal sizes: checked for all pairs before any work starts.

    A file whose content cannot be read (empty, corrupt, not an image) is not an error here: that pair
    fails on its own when it is processed, and the other pairs of a batch go on."""
    for left, right in pairs:
        for p in (left, right):
            if not p.is_file():
                from stereo_unc.errors import InputNotFoundError

                if p.is_dir():
                    raise InputNotFoundError(f"input {p} is a directory, expected an image file")
                raise InputNotFoundError(f"input not found: {p}")
        try:
            a, b = image_size(left), image_size(right)
        except InvalidInputError:
            continue
        if a != b:
            raise SizeMismatchError(f"{left} is {a[0]}x{a[1]} but {right} is {b[0]}x{b[1]}")


def sparsify(pred: Prediction, mask_occluded: bool, density: float | None) -> tuple[np.ndarray, dict[str, Any]]:
    """Disparity with untrusted pixels set to +inf (the "no value" of PFM / KITTI): occluded (p > 0.5) and/or
    all but the ``density`` fraction with the lowest total uncertainty."""
    disp = pred.disparity.astype(np.float32).copy()
    info: dict[str, Any] = {}
    if mask_occluded:
        if pred.occlusion is None:
            raise OptionError("--mask-occluded: these weights predict no occlusion")
        disp[pred.occlusion > 0.5] = np.inf
        info["masked_occluded_fraction"] = float((pred.occlusion > 0.5).mean())
    if density is not None:
        if not 0 < density <= 1:
            raise OptionError(f"--confidence-density must be in (0, 1], got {density}")
        total = pred.total
        if total is None:
            raise OptionError("--confidence-density needs uncertainty outputs (these weights have none)")
        u = np.where(np.isfinite(disp), total, np.inf)
        k = int(round(density * u.size))
        if k < u.size:
            thresh = np.partition(u.ravel(), max(k - 1, 0))[max(k - 1, 0)]
            disp[u > thresh] = np.inf
        info["confidence_density"] = density
    info["density"] = float(np.isfinite(disp).mean())
    return disp, info


def point_cloud(depth: np.ndarray, left: np.ndarray, focal: float, cx: float, cy: float) -> np.ndarray:
    """[M, 6] points (x, y, z in metres, left camera frame; r, g, b) for finite depths."""
    ys, xs = np.nonzero(np.isfinite(depth) & (depth > 0))
    z = depth[ys, xs]
    x = (xs - cx) * z / focal
    y = (ys - cy) * z / focal
    rgb = left[ys, xs].astype(np.float32)
    return np.column_stack([x, y, z, rgb]).astype(np.float32)


def _depth(disp: np.ndarray, opts: PredictOptions, shape: tuple[int, int]) -> tuple[np.ndarray | None, Any]:
    from stereo_unc.io.calib import depth_from_disparity

    if opts.calib is not None:
        c = opts.calib
        return c.depth(disp), (c.focal, float(c.cam0[0, 2]), float(c.cam0[1, 2]))
    if opts.focal and opts.baseline_m:
        h, w = shape
        return depth_from_disparity(disp, opts.focal, opts.baseline_m, opts.doffs), (opts.focal, w / 2, h / 2)
    if opts.focal or opts.baseline_m:
        raise OptionError("depth needs both --focal and --baseline (or --calib)")
    return None, None


def load_pair(predictor: StereoPredictor, left_path: Path, right_path: Path,
              opts: PredictOptions) -> tuple[np.ndarray, np.ndarray, TilePlan | None, float]:
    """Memory plan (from the header), decode, size check: (left, right, tile plan, seconds)."""
    t0 = time.perf_counter()
    tile = check_memory(predictor, left_path, opts)
    left, right = read_pair(left_path, right_path)
    if min(left.shape[:2]) < MIN_SIZE:
        raise InvalidInputError(f"image {left_path} is {left.shape[1]}x{left.shape[0]}: too small, at least "
                                f"{MIN_SIZE}x{MIN_SIZE} pixels needed")
    return left, right, tile, time.perf_counter() - t0


def predict_one(predictor: StereoPredictor, left_path: Path, right_path: Path, stem: str,
                opts: PredictOptions, done: tuple[np.ndarray, np.ndarray, Prediction, float] | None = None
                ) -> dict[str, Any]:
    """Predict one pair and write its outputs; returns the sidecar record. ``done``: (left, right, prediction,
    read seconds) already computed by a batch."""
    if done is None:
        left, right, tile, t_read = load_pair(predictor, left_path, right_path, opts)
        pred = predictor.predict(left, right, max_disp=opts.max_disp, scale=opts.scale,
                                 tile_rows=tile.rows if tile else None, tile_overlap=tile.overlap if tile else None,
                                 intervals=opts.intervals)
    else:
        left, right, pred, t_read = done
    disp, sparse_info = sparsify(pred, opts.mask_occluded, opts.confidence_density)
    depth, cam = _depth(disp, opts, disp.shape)
    points = point_cloud(depth, left, *cam) if depth is not None else None
    if pred.occlusion is not None and depth is not None:
        occl = pred.occlusion > 0.5
        depth = np.where(occl, np.nan, depth)
        points = point_cloud(depth, left, *cam)
    ranges = {"disparity": _range(disp)}
    for k in ("aleatoric", "epistemic", "occlusion", "mogel_aleatoric", "mogel_epistemic"):
        a = getattr(pred, k)
        if a is not None:
            ranges[k] = _range(a)
    if depth is not None:
        ranges["depth_m"] = _range(depth)
    for k, hw in pred.intervals.items():
        ranges[f"halfwidth{k}"] = _range(hw)
    rec: dict[str, Any] = {
        "stereo_unc_version": __version__,
        "inputs": {"left": str(left_path), "right": str(right_path), "size": [left.shape[1], left.shape[0]]},
        "weights": predictor.describe(),
        "options": {"max_disp": opts.max_disp, "max_disp_used": pred.meta.get("max_disp"),
                    "max_disp_source": pred.meta.get("max_disp_source"), "scale": opts.scale,
                    "downsample": predictor.downsample, "formats": list(opts.formats),
                    "mask_occluded": opts.mask_occluded, "confidence_density": opts.confidence_density,
                    "calib": bool(opts.calib), "intervals": list(opts.intervals)},
        "command": opts.command,
        "timings_s": {**{k: round(v, 4) for k, v in (opts.process_timings or {}).items()}, "read": round(t_read, 4),
                      **pred.meta.get("timings_s", {})},
        "outputs": pred.meta.get("outputs", []),
        "notes": pred.meta.get("notes", []),
        "units": {"disparity": "px, left view, +inf = no value", "aleatoric": "px^2", "epistemic": "px^2",
                  **({"mogel_aleatoric": "px^2", "mogel_epistemic": "px^2"} if pred.mogel_aleatoric is not None
                     else {}),
                  "depth": "m", **({"halfwidth": "px: disparity -+ q is the central predictive interval"}
                                   if pred.intervals else {})},
        "value_ranges": ranges,
        "sparsity": sparse_info,
        "tiling": pred.meta.get("tiling"),
        "batch": pred.meta.get("batch"),
        # the steps that ran (pipeline), how the range was decided and whether it is doubted, the exposure gain and
        # smoothing, the clamp to the range and the variance bound (stereo_unc.classical.range / photometric,
        # stereo_unc.inference.prediction); None where a step did not run
        **{k: pred.meta.get(k) for k in SIDECAR_GUARDS},
    }
    if "summary" in pred.meta:
        rec["summary"] = pred.meta["summary"]
    if "novelty" in pred.meta:  # how far the left view lies outside the ensemble's training images (stereo_unc.novelty)
        rec["novelty"] = pred.meta["novelty"]
    outs = PairOutputs(stem=stem, disparity=disp, left=left, aleatoric=pred.aleatoric, epistemic=pred.epistemic,
                       mogel_aleatoric=pred.mogel_aleatoric, mogel_epistemic=pred.mogel_epistemic,
                       components=pred.components, occlusion=pred.occlusion, depth=depth, points=points,
                       formats=opts.formats, sidecar=rec, max_disp=pred.meta.get("max_disp"),
                       intervals=pred.intervals)
    t = time.perf_counter()
    files = write_pair_outputs(outs, opts.out_dir, overwrite=opts.overwrite)
    rec["timings_s"]["write"] = round(time.perf_counter() - t, 4)
    rec["files"] = {k: str(v) for k, v in files.items()}
    rec["status"] = "ok"
    return rec


def _range(a: np.ndarray) -> list[float] | None:
    """[min, max] of the finite values (None when there are none); no copy when all are finite."""
    finite = np.isfinite(a)
    f = a if finite.all() else a[finite]
    return [float(f.min()), float(f.max())] if f.size else None


def predict_pairs(predictor: StereoPredictor, pairs: list[tuple[Path, Path]], stems: list[str],
                  opts: PredictOptions,
                  on_done: Callable[[dict[str, Any]], None] | None = None) -> list[dict[str, Any]]:
    """Run every pair; a failing pair is recorded and the rest go on (unless ``fail_fast``)."""
    if opts.overwrite and opts.skip_existing:
        raise OptionError("--overwrite and --skip-existing exclude each other")
    for f in opts.formats:
        from stereo_unc.io.writers import FORMATS

        if f not in FORMATS:
            raise OptionError(f"--format must be one of {', '.join(FORMATS)}, got {f!r}")
    records: list[dict[str, Any]] = []
    items = list(zip(pairs, stems, strict=True))
    step = max(1, int(opts.batch))
    for k in range(0, len(items), step):
        for rec in _predict_chunk(predictor, items[k:k + step], opts):
            records.append(rec)
            if on_done:
                on_done(rec)
    return records


def _failed(lp: Path, rp: Path, e: BaseException) -> dict[str, Any]:
    if isinstance(e, MemoryError):
        return {"inputs": {"left": str(lp), "right": str(rp)}, "status": "failed",
                "error": f"out of memory on {lp} ({e})", "exit_code": 8}
    return {"inputs": {"left": str(lp), "right": str(rp)}, "status": "failed", "error": str(e),
            "exit_code": getattr(e, "exit_code", 1)}


def _predict_chunk(predictor: StereoPredictor, chunk: list[tuple[tuple[Path, Path], str]],
                   opts: PredictOptions) -> list[dict[str, Any]]:
    """One ``--batch`` worth of pairs: same-size, untiled pairs share one network pass; a failing pair is
    recorded and the others go on (unless ``fail_fast``)."""
    recs: dict[int, dict[str, Any]] = {}
    todo: list[tuple[int, Path, Path, str, PredictOptions]] = []
    for i, ((lp, rp), stem) in enumerate(chunk):
        if opts.skip_existing and outputs_complete(opts.out_dir, stem):
            recs[i] = {"inputs": {"left": str(lp), "right": str(rp)}, "status": "skipped", "stem": stem}
            continue
        pair_opts = opts
        if opts.skip_existing and _remove_leftovers(opts.out_dir, stem):
            # an interrupted earlier run left part of this pair: redo it, replacing its own files
            pair_opts = dataclasses.replace(opts, overwrite=True)
        todo.append((i, lp, rp, stem, pair_opts))
    loaded: dict[int, tuple[np.ndarray, np.ndarray, float]] = {}
    if len(todo) > 1 and opts.scale == 1.0 and not opts.intervals:  # intervals: one pair at a time
        for i, lp, rp, _, po in todo:
            try:
                left, right, tile, t_read = load_pair(predictor, lp, rp, po)
                if tile is None:
                    loaded[i] = (left, right, t_read)
            except (StereoUncError, MemoryError) as e:
                if opts.fail_fast:
                    raise
                recs[i] = _failed(lp, rp, e)
        groups: dict[tuple[int, ...], list[int]] = {}
        for i, (left, _, _) in loaded.items():
            groups.setdefault(left.shape, []).append(i)
        preds: dict[int, Prediction] = {}
        for idx in groups.values():
            if len(idx) < 2:
                continue
            try:
                out = predictor.predict_many([loaded[i][0] for i in idx], [loaded[i][1] for i in idx],
                                             max_disp=opts.max_disp)
                preds.update(zip(idx, out, strict=True))
            except (StereoUncError, MemoryError):
                pass  # fall back to one pair at a time below, where each failure is its own
    else:
        preds = {}
    for i, lp, rp, stem, po in todo:
        if i in recs:
            continue
        try:
            done = (loaded[i][0], loaded[i][1], preds[i], loaded[i][2]) if i in preds else None
            recs[i] = predict_one(predictor, lp, rp, stem, po, done=done)
        except (StereoUncError, MemoryError) as e:
            if opts.fail_fast:
                raise
            recs[i] = _failed(lp, rp, e)
    return [recs[i] for i in range(len(chunk))]


def _all_output_names(stem: str) -> list[str]:
    """Every file name a pair with this stem can produce (all maps and formats), sidecar included."""
    from stereo_unc.io.writers import FORMATS

    z = np.zeros((1, 1), np.float32)
    full = PairOutputs(stem=stem, disparity=z, left=np.zeros((1, 1, 3), np.uint8), aleatoric=z, epistemic=z,
                       mogel_aleatoric=z, mogel_epistemic=z, components=z, occlusion=z, depth=z,
                       points=np.zeros((0, 6), np.float32), formats=FORMATS)
    return [p.name for p in plan_outputs(full, Path(".")).values()] + [sidecar_path(Path("."), stem).name]


def _remove_leftovers(out_dir: Path, stem: str) -> bool:
    """For ``--skip-existing`` on an incomplete pair: delete temporary files an interrupted writer left
    (``.<name>.*.part*``) and say whether any of the pair's own output files are present."""
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        return False
    present = False
    for name in _all_output_names(stem):
        for tmp in out_dir.glob(f".{glob.escape(name)}.*.part*"):
            tmp.unlink(missing_ok=True)
        present = present or (out_dir / name).exists()
    return present


def load_calib(path: str | None) -> Calib | None:
    if not path:
        return None
    return read_calib(path)


__all__ = ["predict_pairs", "predict_one", "check_sizes", "sparsify", "load_calib"]
