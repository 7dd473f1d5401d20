"""Per-pair outputs: every file named after the left image's stem, all-or-nothing, sidecar last.

``plan_outputs`` decides the file names; ``write_pair_outputs`` refuses before writing anything if a file
exists (unless ``overwrite``), renders and encodes every file in memory (on a few threads: the PNG, deflate and
numpy work releases the GIL), then writes each file atomically, and writes the JSON sidecar last: a pair whose
sidecar exists and lists only present files is complete (``outputs_complete``, used by ``--skip-existing``).

Encoding choices, for speed at full resolution (2964x1988: 5.9 s of CPU before, measured on the default's maps):
pictures are PNGs at zlib level 3 with no row filter (``PNG_FILTER``: libpng's adaptive filter tries all five per
row; without it they encode twice as fast and are 3-6 % larger), and the float maps are uncompressed TIFFs
(``TIFF_COMPRESSION``: deflate took 0.7 s per full-resolution map and saved 9 %, float noise does not compress).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from stereo_unc.errors import OutputError, OutputExistsError
from stereo_unc.io.arrays import encode_npy
from stereo_unc.io.atomic import atomic_write_bytes, atomic_write_text
from stereo_unc.io.colour import (
    component_map_picture,
    kitti_disparity_colour,
    make_panel,
    uncertainty_colour,
    uncertainty_range,
)
from stereo_unc.io.images import encode_png
from stereo_unc.io.kitti_png import encode_kitti_disp
from stereo_unc.io.pfm import encode_pfm
from stereo_unc.io.tiff import encode_tiff

FORMATS = ("kitti-png", "tiff", "npy")
UNITS_VAR = "px^2 (variance of the disparity, pixels squared)"
#: the variance maps are bounded by the searched range (stereo_unc.inference.prediction._bound_variance)
BOUND_NOTE = ", times c / (V + c) with V their sum and c = max_disp^2 / 4 (the sidecar's variance_bound)"
#: zlib level and row filter of the colourised PNGs and the panel (see the module docstring)
PNG_COMPRESSION = 3
PNG_FILTER = "none"
#: compression of the float TIFF maps (tifffile's name; None = none, see the module docstring)
TIFF_COMPRESSION: str | None = None
#: most threads that render and encode one pair's files
MAX_WRITE_THREADS = 4


@dataclass
class PairOutputs:
    """What to write for one pair: raw maps and extras (depth, points) already computed by the caller."""

    stem: str
    disparity: np.ndarray  # +inf = no value
    left: np.ndarray  # uint8 RGB, for the panel and the point colours
    aleatoric: np.ndarray | None = None
    epistemic: np.ndarray | None = None
    components: np.ndarray | None = None
    occlusion: np.ndarray | None = None
    # with a refinement ensemble, MoG-EL's own split (aleatoric / epistemic are then the ensemble's split)
    mogel_aleatoric: np.ndarray | None = None
    mogel_epistemic: np.ndarray | None = None
    depth: np.ndarray | None = None  # metres, NaN = no value
    points: np.ndarray | None = None  # [M, 6] xyz (m) + rgb
    intervals: dict[str, np.ndarray] = field(default_factory=dict)  # level name ("68") -> half-width (px)
    formats: tuple[str, ...] = ()
    sidecar: dict[str, Any] = field(default_factory=dict)
    max_disp: float | None = None


def sidecar_path(out_dir: Path, stem: str) -> Path:
    return out_dir / f"{stem}.json"


def plan_outputs(o: PairOutputs, out_dir: Path) -> dict[str, Path]:
    """Every file this pair will produce, by role."""
    s = o.stem
    files = {"disparity_pfm": f"{s}_disp.pfm", "disparity_color": f"{s}_disp_color.png", "panel": f"{s}_panel.png"}
    if "kitti-png" in o.formats:
        files["disparity_kitti_png"] = f"{s}_disp_kitti.png"
    if "tiff" in o.formats:
        files["disparity_tiff"] = f"{s}_disp.tiff"
    if "npy" in o.formats:
        files["disparity_npy"] = f"{s}_disp.npy"
    if o.aleatoric is not None:
        files["aleatoric_tiff"] = f"{s}_aleatoric.tiff"
        files["aleatoric_color"] = f"{s}_aleatoric_color.png"
    if o.epistemic is not None:
        files["epistemic_tiff"] = f"{s}_epistemic.tiff"
        files["epistemic_color"] = f"{s}_epistemic_color.png"
    if o.mogel_aleatoric is not None and o.mogel_epistemic is not None:
        files["mogel_aleatoric_tiff"] = f"{s}_mogel_aleatoric.tiff"
        files["mogel_epistemic_tiff"] = f"{s}_mogel_epistemic.tiff"
    if o.components is not None:
        files["components_png"] = f"{s}_components.png"
        files["components_color"] = f"{s}_components_color.png"
    if o.occlusion is not None:
        files["occlusion_tiff"] = f"{s}_occlusion.tiff"
    if o.depth is not None:
        files["depth_tiff"] = f"{s}_depth.tiff"
    if o.points is not None:
        files["points_ply"] = f"{s}_points.ply"
    for k in o.intervals:
        files[f"halfwidth{k}_tiff"] = f"{s}_halfwidth{k}.tiff"
    return {k: out_dir / v for k, v in files.items()}


def outputs_complete(out_dir: Path, stem: str) -> bool:
    """True when the pair's sidecar exists, parses, and every file it lists is present."""
    sc = sidecar_path(out_dir, stem)
    try:
        rec = json.loads(sc.read_text())
        return all((out_dir / Path(p).name).is_file() for p in rec.get("files", {}).values())
    except (OSError, ValueError, AttributeError):
        return False


def _ply_bytes(points: np.ndarray) -> bytes:
    """Binary little-endian PLY with float xyz and uchar rgb."""
    n = int(points.shape[0])
    header = ("ply\nformat binary_little_endian 1.0\ncomment stereo-unc point cloud, metres, left camera frame\n"
              f"element vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n").encode()
    rec = np.empty(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])
    rec["x"], rec["y"], rec["z"] = points[:, 0], points[:, 1], points[:, 2]
    rec["r"], rec["g"], rec["b"] = points[:, 3], points[:, 4], points[:, 5]
    return header + rec.tobytes()


def _tiff_meta(what: str, units: str, base: dict[str, Any]) -> dict[str, Any]:
    return {"map": what, "units": units, **base}


def _disparity_picture(o: PairOutputs) -> np.ndarray:
    disp = np.where(np.isfinite(o.disparity), o.disparity, 0)
    return kitti_disparity_colour(disp, o.max_disp if o.max_disp else None, legend=True)


def _uncertainty_picture(arr: np.ndarray, label: str) -> np.ndarray:
    lo, hi = uncertainty_range(arr)
    return uncertainty_colour(arr, lo, hi, legend=True, label=label)


_UNC_LABELS = {"aleatoric": "aleatoric variance (px^2, log)", "epistemic": "epistemic variance (px^2, log)"}


def _panel(o: PairOutputs, pics: dict[str, np.ndarray]) -> np.ndarray:
    """The overview panel from the already rendered pictures."""
    tiles = [o.left, pics["disparity_color"]]
    titles = ["left image", "disparity (px)"]
    if o.aleatoric is not None and o.epistemic is not None:
        tiles.append(_uncertainty_picture(o.aleatoric + o.epistemic, "total variance (px^2, log)"))
        titles.append("total uncertainty (log scale)")
    if o.components is not None:
        tiles.append(pics["components_color"])
        ordered = bool((o.sidecar.get("components") or {}).get("ordered"))
        titles.append("mixture component, sharp -> broad (argmax p_k)" if ordered else "mixture component (argmax p_k)")
    elif o.occlusion is not None:
        tiles.append((np.clip(o.occlusion, 0, 1) * 255).astype(np.uint8))
        titles.append("occlusion probability")
    return make_panel(tiles, titles, columns=2)


def _picture_jobs(o: PairOutputs) -> dict[str, Callable[[], np.ndarray]]:
    """The colourised pictures (all but the panel) by role, as functions that render one each."""
    jobs: dict[str, Callable[[], np.ndarray]] = {"disparity_color": lambda: _disparity_picture(o)}
    for key in ("aleatoric", "epistemic"):
        arr = getattr(o, key)
        if arr is not None:
            jobs[f"{key}_color"] = lambda arr=arr, key=key: _uncertainty_picture(arr, _UNC_LABELS[key])
    if o.components is not None:
        comp, legend = o.components, o.sidecar.get("components")
        jobs["components_color"] = lambda: component_map_picture(comp, legend)
    return jobs


def render_pictures(o: PairOutputs) -> dict[str, np.ndarray]:
    """The colourised PNGs (uint8 RGB) and the panel."""
    pics = {role: job() for role, job in _picture_jobs(o).items()}
    pics["panel"] = _panel(o, pics)
    return pics


def _f32(a: np.ndarray) -> np.ndarray:
    return np.asarray(a, dtype=np.float32)  # no copy when it already is float32


def _map_jobs(o: PairOutputs, files: dict[str, Path]) -> dict[str, Callable[[], bytes]]:
    """Every file but the pictures and the sidecar, by role, as functions that encode one each."""
    base = {k: o.sidecar.get(k) for k in ("weights", "command") if k in o.sidecar}
    comp = TIFF_COMPRESSION

    def tiff(arr: np.ndarray, what: str, units: str) -> Callable[[], bytes]:
        return lambda: encode_tiff(_f32(arr), _tiff_meta(what, units, base), compression=comp)

    jobs: dict[str, Callable[[], bytes]] = {"disparity_pfm": lambda: encode_pfm(o.disparity)}
    if "disparity_kitti_png" in files:
        jobs["disparity_kitti_png"] = lambda: encode_png(encode_kitti_disp(o.disparity))
    if "disparity_tiff" in files:
        jobs["disparity_tiff"] = tiff(o.disparity, "disparity, left view", "px (+inf = no value)")
    if "disparity_npy" in files:
        jobs["disparity_npy"] = lambda: encode_npy(_f32(o.disparity))
    bound = BOUND_NOTE if (o.sidecar.get("variance_bound") or {}).get("max_px2") is not None else ""
    mogel_a = "sum_k p_k beta_k / (alpha_k - 1), per pixel"
    mogel_e = "sum_k p_k beta_k / (nu_k (alpha_k - 1)), per pixel"
    ens = o.mogel_aleatoric is not None and o.mogel_epistemic is not None
    if ens:
        jobs["mogel_aleatoric_tiff"] = tiff(o.mogel_aleatoric, f"MoG-EL's own aleatoric variance: {mogel_a}{bound}",
                                            UNITS_VAR)
        jobs["mogel_epistemic_tiff"] = tiff(o.mogel_epistemic, f"MoG-EL's own epistemic variance: {mogel_e}{bound}",
                                            UNITS_VAR)
    if o.aleatoric is not None:
        what = "the total variance minus the epistemic, per pixel" if ens else mogel_a
        jobs["aleatoric_tiff"] = tiff(o.aleatoric, f"aleatoric uncertainty: {what}{bound}", UNITS_VAR)
    if o.epistemic is not None:
        what = ("the variance of the refinement ensemble's disparities, at most the total, per pixel" if ens
                else mogel_e)
        jobs["epistemic_tiff"] = tiff(o.epistemic, f"epistemic uncertainty: {what}{bound}", UNITS_VAR)
    if o.components is not None:
        comp_map = o.components
        jobs["components_png"] = lambda: encode_png(np.clip(comp_map, 0, 255).astype(np.uint8))
    if o.occlusion is not None:
        jobs["occlusion_tiff"] = tiff(o.occlusion, "occlusion probability", "probability in [0, 1]")
    if o.depth is not None:
        jobs["depth_tiff"] = tiff(o.depth, "depth Z = baseline * f / (d + doffs)", "m (NaN = no value)")
    if o.points is not None:
        pts = o.points
        jobs["points_ply"] = lambda: _ply_bytes(pts)
    for k, hw in o.intervals.items():
        jobs[f"halfwidth{k}_tiff"] = tiff(hw, f"half-width q of the central {k} % predictive interval disparity -+ q "
                                          "of the calibrated Student-t mixture (stereo_unc.mogel.interval)", "px")
    return jobs


def _png(img: np.ndarray) -> bytes:
    return encode_png(img, PNG_COMPRESSION, PNG_FILTER)


def write_threads() -> int:
    """Threads for :func:`encode_pair_outputs`: the CPUs this process may use, at most MAX_WRITE_THREADS."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 1
    return max(1, min(MAX_WRITE_THREADS, n))


def encode_pair_outputs(o: PairOutputs, files: dict[str, Path], threads: int | None = None) -> dict[str, bytes]:
    """Render and encode every file of ``plan_outputs`` (not the sidecar) in memory: the bytes by role.

    Maps, pictures and their PNGs are independent jobs on ``threads`` threads (default :func:`write_threads`;
    1 = in this thread); the panel waits for the pictures it shows. The bytes do not depend on ``threads``."""
    threads = write_threads() if threads is None else max(1, int(threads))
    maps, pics = _map_jobs(o, files), _picture_jobs(o)
    if threads == 1:
        out = {role: job() for role, job in maps.items()}
        images = {role: job() for role, job in pics.items()}
        images["panel"] = _panel(o, images)
        out.update({role: _png(img) for role, img in images.items()})
        return {role: out[role] for role in files}
    with ThreadPoolExecutor(max_workers=threads, thread_name_prefix="stereo-unc-write") as pool:
        rendered = {role: pool.submit(job) for role, job in pics.items()}  # first: the panel waits for these

        def panel() -> bytes:  # the longest job (a 1.5 MP PNG): queued next, so it starts once its tiles are
            return _png(_panel(o, {role: fut.result() for role, fut in rendered.items()}))

        encoded: dict[str, Future[bytes]] = {"panel": pool.submit(panel)}
        encoded.update({role: pool.submit(job) for role, job in maps.items()})
        for role, fut in rendered.items():
            encoded[role] = pool.submit(lambda fut=fut: _png(fut.result()))
        return {role: encoded[role].result() for role in files}


def write_pair_outputs(o: PairOutputs, out_dir: Path, overwrite: bool = False,
                       threads: int | None = None) -> dict[str, Path]:
    """Write all outputs of one pair (see module docstring); returns the files by role.

    When the sidecar has a ``timings_s`` dict, its ``write`` entry is set to the seconds spent here before the
    sidecar itself is written (rendering, encoding and the other files). ``threads``: see
    :func:`encode_pair_outputs`."""
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    if not out_dir.exists():
        try:
            out_dir.mkdir(parents=True)
        except OSError as e:
            raise OutputError(f"cannot create output directory {out_dir}: {e.strerror}") from e
    elif not out_dir.is_dir():
        raise OutputError(f"output path {out_dir} exists and is not a directory")
    files = plan_outputs(o, out_dir)
    sc_path = sidecar_path(out_dir, o.stem)
    if not overwrite:
        clash = [p for p in [*files.values(), sc_path] if p.exists()]
        if clash:
            raise OutputExistsError(f"output {clash[0]} exists (use --overwrite to replace, "
                                    "--skip-existing to skip complete pairs)")
    blobs = encode_pair_outputs(o, files, threads)
    existed = {p for p in [*files.values(), sc_path] if p.exists()}
    try:
        for role, path in files.items():
            atomic_write_bytes(path, blobs[role], overwrite=overwrite)
        rec = dict(o.sidecar)
        if isinstance(rec.get("timings_s"), dict):
            rec["timings_s"] = {**rec["timings_s"], "write": round(time.perf_counter() - t0, 4)}
        rec["files"] = {k: p.name for k, p in files.items()}
        atomic_write_text(sc_path, json.dumps(rec, indent=2, default=json_default) + "\n", overwrite=overwrite)
    except BaseException:
        for p in [*files.values(), sc_path]:  # all or nothing: remove what this call created
            if p not in existed:
                p.unlink(missing_ok=True)
        raise
    return files


def json_default(v: Any) -> Any:
    """``json.dumps(default=...)`` for numpy scalars / arrays and paths."""
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, Path):
        return str(v)
    raise TypeError(f"not JSON serialisable: {type(v).__name__}")
