"""Readers for the standard stereo evaluation layouts (one small reader per layout).

Every reader returns a list of :class:`Sample`; nothing is decoded until an attribute is read
(``sample.gt``, ``sample.masks``, ``sample.calib``, ``sample.left`` ...) and each part is read once.

Layouts and what ``root`` is (always the dataset's own top folder):

* ``kitti2015``: root holds ``training/`` with ``image_2`` (left), ``image_3`` (right), ``disp_occ_0``
  (all GT) and optionally ``disp_noc_0`` (non-occluded GT) and ``obj_map`` (0 background, > 0 foreground);
  frames ``NNNNNN_10.png``.  Without ``disp_occ_0`` a ``disp_noc_0`` alone is accepted: it is then the GT
  *and* the nonocc GT (``meta["gt"] == "noc"``, else ``"occ"``), with a note that the all-pixel metrics are
  the devkit's noc figures.
* ``kitti2012``: root holds ``training/`` with ``colored_0``, ``colored_1``, ``disp_occ`` and optionally
  ``disp_noc`` (or ``disp_noc`` alone, as for 2015); no object map (D1-bg/fg are not defined for 2012).
* ``middlebury2014``: root is the MiddEval3 folder holding ``training{F,H,Q}/<Scene>/`` with ``im0.png``,
  ``im1.png``, ``calib.txt``, ``disp0GT.pfm`` and optionally ``mask0nocc.png``; ``resolution`` F, H or Q.
* ``middlebury2005`` / ``middlebury2006``: root holds the scene folders ``<Scene>/`` with ``view1.png``
  (left), ``view5.png`` (right) and optionally ``disp1.png`` (8-bit left-view GT, disparity = value /
  scale, 0 = unknown); ``resolution`` third, half or full (scale 3, 2, 1; default third, the usual
  download).  The 8-bit encoding bounds the GT at 255 / scale px (``meta["disp_bound"]``).  A scene whose
  width fits another resolution than the one given is refused when its GT is read (the full-size scenes
  are 1240..1396 px wide, so third size is ~413..465 px).  No occlusion masks: ``all`` = known GT only.
* ``middlebury2001`` / ``middlebury2003``: root holds ``<Scene>/`` with ``im2`` (left), ``im6`` (right)
  and optionally ``disp2`` (left-view GT, value / ``gt_scale``, 0 = unknown), each as ``.ppm`` / ``.pgm``
  or ``.png`` (a scene's ``.ppm`` / ``.pgm`` is taken when both exist).  ``gt_scale`` defaults to 8 for
  2001 (Sawtooth, Venus, Bull, Poster, Barn1, Barn2) and 4 for 2003 (Cones, Teddy at quarter size, the
  size of the benchmark and of both its PPM/PGM and PNG files); give 2 / 1 for the half / full-size 2003
  files.  Tsukuba (``scene1.row3.col3.ppm``, ``truedisp.row3.col3.pgm``, scale 16) does not follow this
  layout: read it with ``generic``.
* ``eth3d``: root holds ``two_view_training/<scene>/{im0.png, im1.png, calib.txt}`` and
  ``two_view_training_gt/<scene>/{disp0GT.pfm, mask0nocc.png}`` (GT and masks optional per scene).
* ``sceneflow``: root is the ``FlyingThings3D`` folder (a folder that holds ``FlyingThings3D/`` is accepted
  too) with ``frames_{cleanpass,finalpass}/TEST/{A,B,C}/NNNN/{left,right}/NNNN.png`` and
  ``disparity/TEST/{A,B,C}/NNNN/left/NNNN.pfm``; ``pass_`` clean or final.
* ``generic``: ``left``, ``right`` and optional ``gt`` glob patterns (sorted, paired by order); GT as PFM,
  KITTI 16-bit PNG (value / 256) or Middlebury 8-bit PNG / PGM (value / ``gt_scale``), 0 = unknown in PNGs
  and non-finite = unknown in PFMs; ``gt_invalid`` marks one more decoded value as unknown (e.g. 0 in a
  PFM).

Masks use these names: ``nonocc`` (Middlebury / ETH3D mask == 255, KITTI: valid in ``disp_noc``),
``occluded`` (mask == 128), ``valid`` (mask != 0), ``fg`` (KITTI obj_map > 0), ``lt192`` (Scene Flow,
0 <= gt < 192).  ``sample.parts`` names the parts that exist (``gt``, ``noc``, ``obj_map``, ``mask``,
``calib``) and ``sample.notes`` says which metrics must be skipped for the missing ones.
"""

from __future__ import annotations

import glob as globlib
import os
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from stereo_unc.errors import DatasetError, InvalidInputError, OptionError, SizeMismatchError

__all__ = ["Sample", "open_dataset", "DATASETS", "read_gt_file"]

Loader = Callable[[], Any]


class Sample:
    """One stereo pair of a dataset with lazily loaded ground truth, masks and calibration.

    Attributes: ``name``, ``left_path``, ``right_path``, ``gt_path`` (or ``None``), ``meta`` (dict with
    ``dataset`` and layout specifics), ``parts`` (frozenset of parts present), ``notes`` (list of str).
    Lazy properties: ``gt`` (float32 [H, W], +inf unknown, or ``None`` without GT), ``masks``
    (``dict[str, bool array]``), ``calib`` (``Calib`` or ``None``), ``left`` / ``right`` (uint8 RGB).
    """

    def __init__(
        self, name: str, left_path: Path, right_path: Path, *, gt_path: Path | None = None,
        gt_loader: Loader | None = None, masks_loader: Loader | None = None,
        calib_loader: Loader | None = None, alt_gt_loaders: dict[str, Loader] | None = None,
        meta: dict[str, Any] | None = None, parts: set[str] | None = None, notes: list[str] | None = None,
    ) -> None:
        self.name = name
        self.left_path = Path(left_path)
        self.right_path = Path(right_path)
        self.gt_path = gt_path
        self.meta: dict[str, Any] = dict(meta or {})
        self.parts: frozenset[str] = frozenset(parts or ())
        self.notes: list[str] = list(notes or [])
        self._loaders: dict[str, Loader | None] = {
            "gt": gt_loader, "masks": masks_loader, "calib": calib_loader,
        }
        self._alt = dict(alt_gt_loaders or {})
        self._cache: dict[str, Any] = {}

    def _get(self, key: str, default: Any = None) -> Any:
        if key not in self._cache:
            loader = self._loaders.get(key)
            self._cache[key] = loader() if loader is not None else default
        return self._cache[key]

    @property
    def gt(self) -> np.ndarray | None:
        """Ground-truth disparity, float32 [H, W], +inf where unknown; ``None`` when the sample has none."""
        return self._get("gt")

    @property
    def masks(self) -> dict[str, np.ndarray]:
        """Named boolean masks (see the module docstring); empty when the layout part is absent."""
        m = self._get("masks")
        return m if m is not None else {}

    @property
    def calib(self) -> Any:
        """``stereo_unc.io.calib.Calib`` when the layout has a calib.txt, else ``None``."""
        return self._get("calib")

    @property
    def left(self) -> np.ndarray:
        """Left image, uint8 RGB [H, W, 3] (read on every access; not cached)."""
        from stereo_unc.io.images import read_image

        return read_image(self.left_path)

    @property
    def right(self) -> np.ndarray:
        """Right image, uint8 RGB [H, W, 3] (read on every access; not cached)."""
        from stereo_unc.io.images import read_image

        return read_image(self.right_path)

    def has(self, part: str) -> bool:
        """Whether the optional part (``gt``, ``noc``, ``obj_map``, ``mask``, ``calib``) exists."""
        return part in self.parts

    def gt_masked(self, mask: str) -> np.ndarray | None:
        """GT restricted to a region: +inf outside ``masks[mask]``.

        For KITTI ``nonocc`` this is the ``disp_noc`` file itself (as the devkit evaluates it).  ``None`` when
        there is no GT or no such mask.
        """
        if mask in self._alt:
            key = f"alt:{mask}"
            if key not in self._cache:
                self._cache[key] = self._alt[mask]()
            return self._cache[key]
        gt = self.gt
        m = self.masks.get(mask)
        if gt is None or m is None:
            return None
        return np.where(m, gt, np.float32(np.inf)).astype(np.float32)

    def __repr__(self) -> str:
        return f"Sample({self.name!r}, dataset={self.meta.get('dataset')!r}, parts={sorted(self.parts)})"


# --------------------------------------------------------------------------------------------- helpers


def _require_dir(path: Path, what: str) -> Path:
    if not path.is_dir():
        raise DatasetError(f"{what}: expected directory {path} does not exist")
    return path


def _pfm_gt(path: Path) -> np.ndarray:
    from stereo_unc.io.pfm import read_pfm

    d = read_pfm(path)
    if d.ndim == 3:
        d = d[:, :, 0]
    d = np.ascontiguousarray(d, dtype=np.float32)
    d[~np.isfinite(d)] = np.inf
    return d


def _kitti_gt(path: Path) -> np.ndarray:
    from stereo_unc.io.kitti_png import read_kitti_disp

    return read_kitti_disp(path)


def _middlebury_png_gt(path: Path, scale: float) -> np.ndarray:
    from stereo_unc.io.images import read_image_raw

    raw = read_image_raw(path, "Middlebury disparity PNG")
    if raw.ndim == 3:
        raw = raw[:, :, 0]
    d = raw.astype(np.float32) / np.float32(scale)
    d[raw == 0] = np.inf
    return d


def read_gt_file(path: str | os.PathLike[str], fmt: str = "auto", scale: float | None = None,
                 invalid: float | None = None) -> np.ndarray:
    """Read a GT disparity file: ``pfm``, ``kitti`` (16-bit PNG / 256) or ``middlebury`` (8-bit PNG or PGM /
    scale).

    ``auto`` picks PFM by the ``.pfm`` suffix; for PNGs / PGMs it uses KITTI for 16-bit files and Middlebury
    for 8-bit files (which needs ``scale``, e.g. 4 for the quarter-size 2003 sets).  0 in a PNG is unknown,
    as is any non-finite PFM value; ``invalid`` names one more "unknown" value, compared with the decoded
    disparity (e.g. 0 for a PFM that stores 0 where there is no GT).  Unknown pixels are +inf.
    """
    d = _read_gt_file(Path(path), fmt, scale)
    if invalid is not None:
        d[d == np.float32(invalid)] = np.inf
    return d


def _read_gt_file(p: Path, fmt: str, scale: float | None) -> np.ndarray:
    fmt = fmt.lower()
    if fmt == "auto":
        if p.suffix.lower() == ".pfm":
            fmt = "pfm"
        else:
            from stereo_unc.io.images import read_image_raw

            fmt = "kitti" if read_image_raw(p, "GT disparity").dtype == np.uint16 else "middlebury"
    if fmt == "pfm":
        return _pfm_gt(p)
    if fmt == "kitti":
        return _kitti_gt(p)
    if fmt == "middlebury":
        if scale is None or not scale > 0:
            raise OptionError(f"GT {p} is an 8-bit Middlebury PNG: give its disparity scale (gt_scale > 0)")
        return _middlebury_png_gt(p, float(scale))
    raise OptionError(f"unknown GT format {fmt!r} (use auto, pfm, kitti or middlebury)")


def _mask_loader(path: Path) -> Loader:
    def load() -> dict[str, np.ndarray]:
        from stereo_unc.io.masks import read_middlebury_mask

        return read_middlebury_mask(path)

    return load


def _calib_loader(path: Path) -> Loader:
    def load() -> Any:
        from stereo_unc.io.calib import read_calib

        return read_calib(path)

    return load


# --------------------------------------------------------------------------------------------- KITTI


def _kitti(root: Path, year: int) -> list[Sample]:
    train = _require_dir(root / "training", f"KITTI {year} root {root} has no training/ folder")
    names = (
        {"left": "image_2", "right": "image_3", "occ": "disp_occ_0", "noc": "disp_noc_0", "obj": "obj_map"}
        if year == 2015
        else {"left": "colored_0", "right": "colored_1", "occ": "disp_occ", "noc": "disp_noc", "obj": None}
    )
    for key in ("left", "right"):
        _require_dir(train / names[key], f"KITTI {year} layout")
    noc_dir = train / names["noc"]
    obj_dir = train / names["obj"] if names["obj"] else None
    noc_only = not (train / names["occ"]).is_dir() and noc_dir.is_dir()
    if not noc_only:
        _require_dir(train / names["occ"], f"KITTI {year} layout (or {names['noc']}/ alone)")
    gt_dir = noc_dir if noc_only else train / names["occ"]
    frames = sorted(p.name for p in gt_dir.glob("*_10.png"))
    if not frames:
        raise DatasetError(f"KITTI {year} layout: no *_10.png ground-truth files in {gt_dir}")
    samples = []
    for fname in frames:
        left, right = train / names["left"] / fname, train / names["right"] / fname
        if not left.is_file() or not right.is_file():
            raise DatasetError(f"KITTI {year} layout: {fname} has GT but no image pair in {left.parent}, "
                               f"{right.parent}")
        gt_path = gt_dir / fname
        parts = {"gt"}
        notes: list[str] = []
        noc_path = noc_dir / fname
        obj_path = obj_dir / fname if obj_dir is not None else None
        if noc_only:
            parts.add("noc")
            notes.append(f"{names['occ']} absent: GT is the non-occluded {names['noc']}; all-pixel metrics are "
                         "the devkit's noc figures")
        elif noc_path.is_file():
            parts.add("noc")
        else:
            notes.append(f"{names['noc']} absent: noc metrics skipped")
        if obj_path is not None and obj_path.is_file():
            parts.add("obj_map")
        else:
            notes.append("obj_map absent: D1-bg/fg skipped" if year == 2015 else "KITTI 2012 has no D1-bg/fg")

        def masks(noc_path: Path = noc_path, obj_path: Path | None = obj_path,
                  have: frozenset[str] = frozenset(parts)) -> dict[str, np.ndarray]:
            out: dict[str, np.ndarray] = {}
            if "noc" in have:
                out["nonocc"] = np.isfinite(_kitti_gt(noc_path))
            if "obj_map" in have and obj_path is not None:
                from stereo_unc.io.images import read_image_raw

                om = read_image_raw(obj_path, "KITTI object map")
                out["fg"] = (om if om.ndim == 2 else om[:, :, 0]) > 0
            return out

        alt = {"nonocc": (lambda p=noc_path: _kitti_gt(p))} if "noc" in parts else {}
        samples.append(Sample(
            fname[:-4], left, right, gt_path=gt_path, gt_loader=lambda p=gt_path: _kitti_gt(p),
            masks_loader=masks, alt_gt_loaders=alt, parts=parts, notes=notes,
            meta={"dataset": f"kitti{year}", "frame": fname[:-4], "gt": "noc" if noc_only else "occ"},
        ))
    return samples


# --------------------------------------------------------------------------------------------- Middlebury


def _middlebury(root: Path, resolution: str = "Q") -> list[Sample]:
    res = str(resolution).upper()
    if res not in ("F", "H", "Q"):
        raise OptionError(f"Middlebury resolution must be F, H or Q, got {resolution!r}")
    base = _require_dir(root / f"training{res}", f"Middlebury 2014 root {root} has no training{res}/ folder")
    scenes = sorted(p for p in base.iterdir() if p.is_dir() and (p / "im0.png").is_file())
    if not scenes:
        raise DatasetError(f"Middlebury 2014 layout: no <Scene>/im0.png under {base}")
    samples = []
    for sd in scenes:
        if not (sd / "im1.png").is_file():
            raise DatasetError(f"Middlebury 2014 layout: {sd} has im0.png but no im1.png")
        gt_path = sd / "disp0GT.pfm"
        parts, notes = set(), []
        if gt_path.is_file():
            parts.add("gt")
        else:
            notes.append("disp0GT.pfm absent: no disparity metrics")
        if (sd / "mask0nocc.png").is_file():
            parts.add("mask")
        else:
            notes.append("mask0nocc.png absent: nonocc metrics skipped")
        if (sd / "calib.txt").is_file():
            parts.add("calib")
        else:
            notes.append("calib.txt absent: no ndisp (disparity range not clipped)")
        samples.append(Sample(
            sd.name, sd / "im0.png", sd / "im1.png", gt_path=gt_path if "gt" in parts else None,
            gt_loader=(lambda p=gt_path: _pfm_gt(p)) if "gt" in parts else None,
            masks_loader=_mask_loader(sd / "mask0nocc.png") if "mask" in parts else None,
            calib_loader=_calib_loader(sd / "calib.txt") if "calib" in parts else None,
            parts=parts, notes=notes, meta={"dataset": "middlebury2014", "resolution": res, "scene": sd.name},
        ))
    return samples


# --------------------------------------------------------------------------------------------- Middlebury 2001-2006

#: ``--resolution`` of the 2005 / 2006 sets -> the divisor of their 8-bit ``disp1.png``.
MIDDLEBURY_0506_SCALES: dict[str, int] = {"third": 3, "half": 2, "full": 1}
#: Full-size widths of the 2005 / 2006 scenes (1240 .. 1396 px), with some slack: a width that fits one
#: resolution only tells which size a folder holds, so a wrong ``--resolution`` is refused.
_FULL_WIDTH_0506 = (1200, 1440)
#: Default divisor of the 2001 / 2003 ``disp2`` files (2001: 8; 2003 quarter size, the benchmark's: 4).
MIDDLEBURY_0103_SCALES: dict[int, float] = {2001: 8.0, 2003: 4.0}


def _scene_dirs(root: Path, marker: tuple[str, ...]) -> list[Path]:
    return sorted(p for p in root.iterdir() if p.is_dir() and any((p / m).is_file() for m in marker))


def _first_file(folder: Path, names: tuple[str, ...]) -> Path | None:
    return next((folder / n for n in names if (folder / n).is_file()), None)


def _check_0506_size(gt_path: Path, width: int, year: int, res: str) -> None:
    fits = [r for r, s in MIDDLEBURY_0506_SCALES.items()
            if _FULL_WIDTH_0506[0] <= width * s <= _FULL_WIDTH_0506[1]]
    if fits and res not in fits:
        raise DatasetError(f"Middlebury {year} layout: {gt_path} is {width} px wide, a {fits[0]}-size scene; "
                           f"--resolution {res} does not fit it (give --resolution {fits[0]})")


def _middlebury_0506(root: Path, year: int, resolution: str = "third") -> list[Sample]:
    res = str(resolution).lower()
    if res not in MIDDLEBURY_0506_SCALES:
        raise OptionError(f"Middlebury {year} resolution must be third, half or full, got {resolution!r}")
    scale = MIDDLEBURY_0506_SCALES[res]
    scenes = _scene_dirs(root, ("view1.png",))
    if not scenes:
        raise DatasetError(f"Middlebury {year} layout: no <Scene>/view1.png under {root}")
    samples = []
    for sd in scenes:
        if not (sd / "view5.png").is_file():
            raise DatasetError(f"Middlebury {year} layout: {sd} has view1.png but no view5.png")
        gt_path = sd / "disp1.png"
        has_gt = gt_path.is_file()

        def load(p: Path = gt_path) -> np.ndarray:
            d = _middlebury_png_gt(p, scale)
            _check_0506_size(p, d.shape[1], year, res)
            return d

        samples.append(Sample(
            sd.name, sd / "view1.png", sd / "view5.png", gt_path=gt_path if has_gt else None,
            gt_loader=load if has_gt else None, parts={"gt"} if has_gt else set(),
            notes=[] if has_gt else ["disp1.png absent: no disparity metrics"],
            meta={"dataset": f"middlebury{year}", "resolution": res, "gt_scale": scale, "scene": sd.name,
                  "disp_bound": 255.0 / scale},
        ))
    return samples


def _middlebury_0103(root: Path, year: int, gt_scale: float | None = None) -> list[Sample]:
    scale = MIDDLEBURY_0103_SCALES[year] if gt_scale is None else float(gt_scale)
    if not scale > 0:
        raise OptionError(f"Middlebury {year} GT scale must be > 0, got {gt_scale!r}")
    scenes = _scene_dirs(root, ("im2.ppm", "im2.png"))
    if not scenes:
        raise DatasetError(f"Middlebury {year} layout: no <Scene>/im2.ppm or <Scene>/im2.png under {root}")
    samples = []
    for sd in scenes:
        left = _first_file(sd, ("im2.ppm", "im2.png")) or sd / "im2.png"  # a scene folder holds one of them
        right = _first_file(sd, ("im6.ppm", "im6.png"))
        if right is None:
            raise DatasetError(f"Middlebury {year} layout: {sd} has {left.name} but no im6.ppm or im6.png")
        gt_path = _first_file(sd, ("disp2.pgm", "disp2.png"))
        samples.append(Sample(
            sd.name, left, right, gt_path=gt_path,
            gt_loader=(lambda p=gt_path: _middlebury_png_gt(p, scale)) if gt_path is not None else None,
            parts={"gt"} if gt_path is not None else set(),
            notes=[] if gt_path is not None else ["disp2.pgm / disp2.png absent: no disparity metrics"],
            meta={"dataset": f"middlebury{year}", "gt_scale": scale, "scene": sd.name,
                  "disp_bound": 255.0 / scale},
        ))
    return samples


# --------------------------------------------------------------------------------------------- ETH3D


def _eth3d(root: Path) -> list[Sample]:
    img_base = _require_dir(root / "two_view_training", f"ETH3D root {root} has no two_view_training/ folder")
    gt_base = root / "two_view_training_gt"
    scenes = sorted(p for p in img_base.iterdir() if p.is_dir() and (p / "im0.png").is_file())
    if not scenes:
        raise DatasetError(f"ETH3D layout: no <scene>/im0.png under {img_base}")
    samples = []
    for sd in scenes:
        if not (sd / "im1.png").is_file():
            raise DatasetError(f"ETH3D layout: {sd} has im0.png but no im1.png")
        gd = gt_base / sd.name
        gt_path, mask_path = gd / "disp0GT.pfm", gd / "mask0nocc.png"
        parts, notes = set(), []
        if gt_path.is_file():
            parts.add("gt")
        else:
            notes.append(f"{gt_path} absent: no disparity metrics")
        if mask_path.is_file():
            parts.add("mask")
        else:
            notes.append("mask0nocc.png absent: nonocc metrics skipped")
        if (sd / "calib.txt").is_file():
            parts.add("calib")
        samples.append(Sample(
            sd.name, sd / "im0.png", sd / "im1.png", gt_path=gt_path if "gt" in parts else None,
            gt_loader=(lambda p=gt_path: _pfm_gt(p)) if "gt" in parts else None,
            masks_loader=_mask_loader(mask_path) if "mask" in parts else None,
            calib_loader=_calib_loader(sd / "calib.txt") if "calib" in parts else None,
            parts=parts, notes=notes, meta={"dataset": "eth3d", "scene": sd.name},
        ))
    return samples


# --------------------------------------------------------------------------------------------- Scene Flow


def _sceneflow(root: Path, pass_: str = "clean", max_disp: float = 192.0) -> list[Sample]:
    p = str(pass_).lower()
    if p not in ("clean", "final"):
        raise OptionError(f"Scene Flow pass must be clean or final, got {pass_!r}")
    if not (root / "disparity").is_dir() and (root / "FlyingThings3D" / "disparity").is_dir():
        root = root / "FlyingThings3D"
    frames_dir = _require_dir(root / f"frames_{p}pass" / "TEST",
                              f"FlyingThings3D root {root} has no frames_{p}pass/TEST/ folder")
    disp_dir = _require_dir(root / "disparity" / "TEST",
                            f"FlyingThings3D root {root} has no disparity/TEST/ folder")
    samples = []
    for left in sorted(frames_dir.glob("[ABC]/[0-9][0-9][0-9][0-9]/left/*.png")):
        rel = left.relative_to(frames_dir)
        letter, seq, frame = rel.parts[0], rel.parts[1], left.stem
        right = left.parent.parent / "right" / left.name
        if not right.is_file():
            raise DatasetError(f"FlyingThings3D layout: {left} has no right image {right}")
        gt_path = disp_dir / letter / seq / "left" / f"{frame}.pfm"
        has_gt = gt_path.is_file()

        def masks(gt_path: Path = gt_path) -> dict[str, np.ndarray]:
            g = _pfm_gt(gt_path)
            return {f"lt{max_disp:g}": np.isfinite(g) & (g >= 0) & (g < max_disp)}

        samples.append(Sample(
            f"{letter}/{seq}/{frame}", left, right, gt_path=gt_path if has_gt else None,
            gt_loader=(lambda q=gt_path: _pfm_gt(q)) if has_gt else None,
            masks_loader=masks if has_gt else None, parts={"gt"} if has_gt else set(),
            notes=[] if has_gt else [f"{gt_path} absent: no disparity metrics"],
            meta={"dataset": "sceneflow", "pass": p, "max_disp": max_disp},
        ))
    if not samples:
        raise DatasetError(f"FlyingThings3D layout: no {{A,B,C}}/NNNN/left/*.png under {frames_dir}")
    return samples


# --------------------------------------------------------------------------------------------- generic


def _expand(pattern: str, what: str) -> list[Path]:
    hits = sorted(Path(p) for p in globlib.glob(os.path.expanduser(pattern), recursive=True))
    hits = [h for h in hits if h.is_file()]
    if not hits:
        raise DatasetError(f"generic dataset: the {what} pattern {pattern!r} matches no file")
    return hits


def _common_name(path: Path) -> str:
    return re.sub(r"\.[^.]+$", "", path.name)


def _generic(root: Path | None, left: str | None = None, right: str | None = None, gt: str | None = None,
             gt_format: str = "auto", gt_scale: float | None = None,
             gt_invalid: float | None = None) -> list[Sample]:
    if not left or not right:
        raise OptionError("generic dataset needs left and right glob patterns (--left GLOB --right GLOB)")

    def rooted(pattern: str) -> str:
        return pattern if root is None or os.path.isabs(os.path.expanduser(pattern)) else str(root / pattern)

    lefts, rights = _expand(rooted(left), "left"), _expand(rooted(right), "right")
    if len(lefts) != len(rights):
        raise SizeMismatchError(f"generic dataset: {len(lefts)} left images but {len(rights)} right images")
    gts: list[Path | None] = [None] * len(lefts)
    if gt:
        gl = _expand(rooted(gt), "gt")
        if len(gl) != len(lefts):
            raise SizeMismatchError(f"generic dataset: {len(lefts)} image pairs but {len(gl)} GT files")
        gts = list(gl)
    fmt = gt_format.lower()
    if fmt not in ("auto", "pfm", "kitti", "middlebury"):
        raise OptionError(f"unknown GT format {gt_format!r} (use auto, pfm, kitti or middlebury)")
    if gt_scale is not None and not gt_scale > 0:
        raise OptionError(f"generic dataset: gt_scale must be > 0, got {gt_scale!r}")
    if gt_invalid is not None and not np.isfinite(gt_invalid):
        raise OptionError(f"generic dataset: gt_invalid must be a finite number, got {gt_invalid!r}")
    samples = []
    for lp, rp, gp in zip(lefts, rights, gts, strict=True):
        samples.append(Sample(
            _common_name(lp), lp, rp, gt_path=gp,
            gt_loader=(lambda q=gp: read_gt_file(q, fmt, gt_scale, gt_invalid)) if gp is not None else None,
            parts={"gt"} if gp is not None else set(),
            notes=[] if gp is not None else ["no GT given: no disparity metrics"],
            meta={"dataset": "generic", "gt_format": fmt},
        ))
    return samples


DATASETS = (
    "kitti2015", "kitti2012", "middlebury2014", "middlebury2006", "middlebury2005", "middlebury2003",
    "middlebury2001", "eth3d", "sceneflow", "generic",
)


def open_dataset(name: str, root: str | os.PathLike[str] | None, **opts: Any) -> list[Sample]:
    """List the samples of dataset ``name`` under ``root`` (see the module docstring for layouts).

    Options: ``resolution`` (middlebury2014: F, H, Q, default Q; middlebury2005 / 2006: third, half, full,
    default third), ``gt_scale`` (middlebury2001 / 2003: divisor of disp2, default 8 / 4), ``pass_``
    (sceneflow: clean, final), ``max_disp`` (sceneflow, default 192), ``left`` / ``right`` / ``gt`` /
    ``gt_format`` / ``gt_scale`` / ``gt_invalid`` (generic; patterns relative to ``root`` when given).

    Raises:
        OptionError: unknown dataset name or option.
        DatasetError: the root or a required folder is missing (the message names the expected directory).
    """
    key = name.lower().replace("-", "").replace("_", "")
    if key not in DATASETS:
        raise OptionError(f"unknown dataset {name!r} (choose from {', '.join(DATASETS)})")
    allowed = {
        "kitti2015": set(), "kitti2012": set(), "middlebury2014": {"resolution"}, "eth3d": set(),
        "middlebury2006": {"resolution"}, "middlebury2005": {"resolution"}, "middlebury2003": {"gt_scale"},
        "middlebury2001": {"gt_scale"}, "sceneflow": {"pass_", "max_disp"},
        "generic": {"left", "right", "gt", "gt_format", "gt_scale", "gt_invalid"},
    }[key]
    opts = {k: v for k, v in opts.items() if v is not None}
    bad = sorted(set(opts) - allowed)
    if bad:
        raise OptionError(f"dataset {key} does not take option(s) {', '.join(bad)}")
    if key == "generic":
        r = Path(os.path.expanduser(str(root))) if root is not None else None
        if r is not None and not r.is_dir():
            raise DatasetError(f"generic dataset: expected directory {r} does not exist")
        return _generic(r, **opts)
    if root is None:
        raise OptionError(f"dataset {key} needs --root (the dataset's top folder)")
    r = Path(os.path.expanduser(str(root)))
    _require_dir(r, f"{key} root")
    if key in ("kitti2015", "kitti2012"):
        return _kitti(r, int(key[-4:]))
    if key == "middlebury2014":
        return _middlebury(r, **opts)
    if key in ("middlebury2005", "middlebury2006"):
        return _middlebury_0506(r, int(key[-4:]), **opts)
    if key in ("middlebury2001", "middlebury2003"):
        return _middlebury_0103(r, int(key[-4:]), **opts)
    if key == "eth3d":
        return _eth3d(r)
    if key == "sceneflow":
        return _sceneflow(r, **opts)
    raise InvalidInputError(f"dataset {key} has no reader")  # unreachable: DATASETS is exhaustive
