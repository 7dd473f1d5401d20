"""How a pair fits in memory: the estimate of a predictor's peak (:func:`estimate_memory`), the limit it may use
(:func:`memory_limit`) and the plan that follows from the image header alone (:func:`check_memory`: whole, or row
bands of stereo_unc.inference.tiling)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

from stereo_unc.errors import OptionError, ResourceError, StereoUncError
from stereo_unc.inference.options import PredictOptions
from stereo_unc.inference.tiling import TilePlan

if TYPE_CHECKING:  # the interface both runtimes meet (this module imports neither runtime, nor torch)
    from stereo_unc.inference.protocol import StereoPredictor

MEMORY_ENV = "STEREO_UNC_MAX_MEMORY_GB"


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) from the file header only (stereo_unc.io.images.image_size), falling back to a full
    decode."""
    from stereo_unc.io.images import image_size as header_size

    return header_size(path)


#: bytes per pixel of a cue-head hybrid's untiled prediction, images and outputs included (estimate_memory)
CUE_HYBRID_BYTES = 900
#: the same for the lite runtime (stereo_unc.lite): cv2.dnn keeps each graph's layer outputs (about 450 B/px for each
#: U-Net) and the numpy forward holds full-size maps. Measured (benchmarks-style, fresh process, max_disp 128, peak
#: ru_maxrss over the loaded predictor): 2.13 KB/px at 741x500, 1.94 KB/px at 1482x1000
LITE_HYBRID_BYTES = 2200


def estimate_memory(predictor: StereoPredictor, width: int, height: int, max_disp: int | None = None,
                    scale: float = 1.0) -> int:
    """Approximate peak memory (bytes) of ``predictor.predict`` on a ``width`` x ``height`` pair.

    A deliberately conservative linear model of the tensors alive at the peak (no_grad inference), so
    that an image that cannot fit is refused before any work instead of meeting the OOM killer:

    - every model: decoded images, the SGBM range pass and the outputs, ~``4 * 40`` bytes per pixel;
    - hybrid with a cue head (the shipped default): :data:`CUE_HYBRID_BYTES` per pixel in all, from the
      measurement below (its MoG-EL parameters stay at 1/2 resolution and the moments are built from them in
      row chunks, stereo_unc.inference.predictor), plus SGBM's path buffers (``16 * D`` per image column);
    - other hybrids: the full-resolution refinement input, census bits, the local cost and the U-Net features
      (``4 * (40 + 8 * width)`` bytes per pixel), two full-resolution maps of the MoG-EL head (``4 * 2 *
      (4K + 1)``), SGBM's path buffers and, for the census / learned priors, the
      1/4-resolution cost volume (``4 * 4 * agg_channels * D / 4 / 16`` per pixel); with ``unc_curve`` the
      half-resolution census bits (``4 * 16`` per pixel) and eight 16 MB row chunks of the cost curve;
    - STTR: full-resolution tokenizer features (``4 * 3 * up_dim``) and the epipolar attention,
      ``4 * 3 * nheads * (W / s)^2 * (H / s)``.

    Measured on CPU (``benchmarks/memory_growth.py``: peak ru_maxrss of one untiled predict in a fresh process,
    torch 2.13, max_disp 256, 2964 px wide): the shipped cue-head default grows by 0.80 KB per pixel between 800
    and 1600 rows (2112 / 3969 MB peak; 1.25 KB before its MoG-EL maps stayed at 1/2 resolution), over ~300 MB
    for the interpreter and torch; the previous default (no cue head) by 1.31 KB between 200 and 400 rows
    (estimate 1.48). Older measurements (max_disp 64): cv-census 285 MB at 512x256 (estimate 496); cv-learned at
    max_disp 128 218 MB (528). STTR's term is not measured. For bands, :func:`check_memory` adds the whole image's own
    maps (:data:`WHOLE_IMAGE_BYTES` per pixel of the image) to each band's estimate.
    """
    w = max(1, round(width * scale)) if scale != 1.0 else width
    h = max(1, round(height * scale)) if scale != 1.0 else height
    px = float(w) * float(h)
    d = max_disp if max_disp else min(1024, max(16, w))
    d = min(d, max(16, w))
    total = 4 * 40 * px + 64 * 2**20  # images, outputs, interpreter-side slack
    model = predictor.model
    if model is None or predictor.family == "sgbm":
        return int(total + 16 * d * w + 4 * 8 * px)
    cfg = getattr(model, "cfg", None)
    if predictor.family == "hybrid":
        width_c = int(getattr(cfg, "width", 16))
        k = int(getattr(cfg, "K", 20))
        total += 16 * d * w
        if getattr(predictor, "runtime", "torch") == "lite":
            return int(total + (LITE_HYBRID_BYTES - 4 * 40) * px)
        if getattr(cfg, "cue_head", False):
            # measured as a whole (MoG-EL maps from the 1/2-resolution head in row chunks, census bits and
            # refinement inputs freed once read): 0.80 KB per pixel in all, estimate 0.9
            total += (CUE_HYBRID_BYTES - 4 * 40) * px
        else:
            total += 4 * (40 + 8 * width_c) * px + 4 * 2 * (4 * k + 1) * px
        if getattr(cfg, "prior", "sgbm") != "sgbm":
            total += 4 * 4 * int(getattr(cfg, "agg_channels", 16)) * (d / 4) * px / 16
        if getattr(cfg, "unc_curve", False):  # half-resolution census bits + the row chunks of the cost curve
            from stereo_unc.models.matching import CURVE_CHUNK_BYTES

            total += 4 * 16 * px + 8 * CURVE_CHUNK_BYTES
        return int(total)
    s = int(predictor.downsample or getattr(cfg, "downsample", 3) or 3)
    up = int(getattr(cfg, "up_dim", None) or getattr(cfg, "channel_dim", 128))
    heads = int(getattr(cfg, "nheads", 8))
    total += 4 * 3 * up * px + 4 * 3 * heads * (w / s) ** 2 * (h / s)
    return int(total)


def _meminfo_available() -> int | None:
    from stereo_unc.process import meminfo_available

    return meminfo_available()


def _cgroup_available() -> int | None:
    try:
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        if limit == "max":
            return None
        used = int(Path("/sys/fs/cgroup/memory.current").read_text().strip())
        return max(0, int(limit) - used)
    except (OSError, ValueError):
        return None


def memory_limit(max_memory_gb: float | None = None, device: str = "cpu") -> tuple[int | None, str]:
    """The memory a prediction may use (bytes, or None when unknown) and where that number came from.

    ``max_memory_gb`` wins, then ``$STEREO_UNC_MAX_MEMORY_GB``, then the free memory of the device (CUDA)
    or the memory available now (MemAvailable, bounded by the cgroup limit)."""
    if max_memory_gb is not None:
        src, gb = "--max-memory", max_memory_gb
    elif os.environ.get(MEMORY_ENV, "").strip():
        raw = os.environ[MEMORY_ENV].strip()
        try:
            gb = float(raw)
        except ValueError:
            raise OptionError(f"{MEMORY_ENV}={raw!r} is not a number of GB") from None
        src = MEMORY_ENV
    else:
        if device.startswith("cuda"):
            import torch

            try:
                free, _ = torch.cuda.mem_get_info(torch.device(device))
                return int(free), "free CUDA memory"
            except (RuntimeError, AssertionError):
                return None, "unknown"
        avail = [v for v in (_meminfo_available(), _cgroup_available()) if v is not None]
        return (min(avail), "available memory") if avail else (None, "unknown")
    if not gb > 0:
        raise OptionError(f"{src} must be a positive number of GB, got {gb}")
    return int(gb * 2**30), src


#: bytes per pixel of the whole image alive beside every band of a tiled prediction: the decoded views and their
#: tensors, the prior, the float64 blend accumulators and the outputs (measured 71: 2964x1988, default weights,
#: bands of 656 + 2 x 192 rows, 3.18 GB peak against 2.76 GB for the band alone by benchmarks/memory_growth.py)
WHOLE_IMAGE_BYTES = 96
#: a band's estimate times this while freed blocks stay in the heap (stereo_unc.process.tune_malloc): the bands
#: then run on a heap whose holes do not always fit the next tensor. Measured at 2964x1988 with the default and
#: 2 threads (benchmarks/predict_fullres.py): with 1.15, 3 bands of 672 rows (estimated 3.46 GB) peaked at 4.15 GB;
#: with 1.3, 4 bands of 512 rows peak at 3.59-3.76 GB (4 runs; GB = 2^30 bytes here)
KEPT_HEAP_SLACK = 1.3
DEFAULT_MAX_MEMORY_GB = 4.0  # tiling target when neither --max-memory nor $STEREO_UNC_MAX_MEMORY_GB is given


def kept_heap() -> bool:
    """Whether this process keeps freed blocks in the heap (stereo_unc.process.tune_malloc, which the CLI calls)."""
    from stereo_unc.process import MALLOC_TUNING

    return bool(MALLOC_TUNING)


def check_memory(predictor: StereoPredictor, left_path: Path, opts: PredictOptions) -> TilePlan | None:
    """Decide how to fit a pair in memory, from the image header only (a huge image is never decoded first).

    Returns None when the whole image fits, else the band height for tiling (stereo_unc.inference.tiling);
    ``--tile N`` forces N. Refuses (:class:`ResourceError`, exit 8) when even the smallest band does not fit
    the limit (``--max-memory``, else $STEREO_UNC_MAX_MEMORY_GB, else the smaller of 4 GB and the memory
    available now)."""
    from stereo_unc.inference.tiling import DEFAULT_OVERLAP, rows_for_budget

    ov = predictor.tile_overlap if predictor.model is not None else 0
    forced = TilePlan(opts.tile, ov) if opts.tile else None
    try:
        w, h = image_size(left_path)
    except StereoUncError:
        return forced  # unreadable: read_pair reports it
    limit, src = memory_limit(opts.max_memory_gb, str(predictor.device))
    if opts.max_memory_gb is None and not os.environ.get(MEMORY_ENV):
        default = int(DEFAULT_MAX_MEMORY_GB * 2**30)
        limit, src = (default, "default 4 GB") if limit is None or limit > default else (limit, src)
    if limit is None:
        return forced

    # the image's own maps (and half-width maps), beside every band
    whole = (WHOLE_IMAGE_BYTES + 4 * len(opts.intervals)) * w * h * (opts.scale * opts.scale)
    slack = KEPT_HEAP_SLACK if kept_heap() else 1.0

    def need(width: int, height: int) -> int:
        band = estimate_memory(predictor, width, height, opts.max_disp, opts.scale)
        if opts.intervals:  # each band's raw MoG-EL output at full resolution, and its half-width maps
            band += int((4 * (4 * max(1, predictor.K) + 1) + 4 * len(opts.intervals)) * width * height
                        * opts.scale * opts.scale)
        return band if height >= h else int(band * slack + whole)

    if opts.tile:
        if need(w, min(h, opts.tile + 2 * ov)) > limit:
            raise ResourceError(f"{left_path} ({w}x{h}): a band of {opts.tile} rows needs about "
                                f"{_gb(need(w, opts.tile + 2 * ov))}, more than the {_gb(limit)} allowed ({src})")
        return TilePlan(opts.tile, ov)
    if predictor.model is None:  # SGBM: no tiling, refuse if it cannot fit
        if need(w, h) > limit:
            raise ResourceError(f"{left_path} ({w}x{h}) needs about {_gb(need(w, h))} of memory, more than the "
                                f"{_gb(limit)} allowed ({src}); use --scale < 1 or a smaller image")
        return None
    # the model's overlap, else less context (in steps of the default, down to it) rather than a refusal
    rows = None
    for o in range(ov, DEFAULT_OVERLAP - 1, -DEFAULT_OVERLAP):
        rows = rows_for_budget(w, h, need, limit, overlap=o)
        if rows is not None:
            ov = o
            break
    if rows is None:
        raise ResourceError(f"{left_path} ({w}x{h}) does not fit in {_gb(limit)} ({src}) even in bands of 64 rows; "
                            "use --scale < 1 or raise --max-memory")
    if rows >= h:
        return None
    from stereo_unc.inference.tiling import balanced_rows

    return TilePlan(balanced_rows(h, rows), ov)


def _gb(n: int) -> str:
    return f"{n / 2**30:.1f} GB" if n >= 2**30 else f"{n / 2**20:.0f} MB"
