"""Float32 TIFF maps with a JSON metadata dictionary in the ImageDescription tag."""

from __future__ import annotations

import io
import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import tifffile

from stereo_unc.errors import InvalidInputError
from stereo_unc.io.atomic import atomic_path
from stereo_unc.io.images import read_file_bytes

__all__ = ["encode_tiff", "read_tiff", "write_tiff"]


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    raise TypeError(f"TIFF metadata value of type {type(obj).__name__} is not JSON serialisable")


def _checked(arr: np.ndarray) -> np.ndarray:
    a = np.asarray(arr)
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise ValueError(f"TIFF map must be real numbers, got {a.dtype}")
    if a.ndim not in (2, 3) or a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(f"TIFF map must be a non-empty [H,W] or [H,W,C] array, got shape {a.shape}")
    return np.ascontiguousarray(a, dtype=np.float32)


def _imwrite(target: Any, a: np.ndarray, meta: dict[str, Any] | None, compression: str | None) -> None:
    description = json.dumps(dict(meta or {}), default=_json_default, sort_keys=True)
    tifffile.imwrite(target, a, description=description, metadata=None, compression=compression,
                     photometric="minisblack")


def encode_tiff(arr: np.ndarray, meta: dict[str, Any] | None = None, compression: str | None = "zlib") -> bytes:
    """The bytes :func:`write_tiff` writes, in memory (the per-pair writers encode on several threads)."""
    buf = io.BytesIO()
    _imwrite(buf, _checked(arr), meta, compression)
    return buf.getvalue()


def write_tiff(
    path: str | os.PathLike[str],
    arr: np.ndarray,
    meta: dict[str, Any] | None = None,
    overwrite: bool = False,
    compression: str | None = "zlib",
) -> Path:
    """Write a float array ``[H, W]`` (or ``[H, W, C]``) as a float32 TIFF, atomically.

    ``meta`` (units, what the map is, model, command, ...) is stored as ``json.dumps(meta)`` in the
    ImageDescription tag; numpy scalars / arrays and paths are converted. NaN and inf are stored as
    is (in the map and, as JSON extensions NaN / Infinity, in the metadata). ``compression``: tifffile's
    name (``"zlib"``: deflate; None: none).
    """
    a = _checked(arr)
    dest = Path(path)
    with atomic_path(dest, overwrite) as tmp:
        _imwrite(tmp, a, meta, compression)
    return dest


def read_tiff(path: str | os.PathLike[str]) -> tuple[np.ndarray, dict[str, Any]]:
    """Read a TIFF written by :func:`write_tiff`: returns ``(array, meta)``.

    ``meta`` is the JSON dictionary from the ImageDescription tag; a description that is not a JSON
    object is returned as ``{"description": text}``, and no description as ``{}``.

    Raises:
        InputNotFoundError: missing, directory or unreadable.
        InvalidInputError: empty, not a TIFF, or truncated.
    """
    p = Path(path)
    read_file_bytes(p, "TIFF file")  # existence / readability / emptiness checks with our errors
    try:
        with tifffile.TiffFile(p) as tif:
            if not tif.pages:
                raise InvalidInputError(f"TIFF file {p} holds no image")
            page = tif.pages[0]
            description = getattr(page, "description", "") or ""
            arr = page.asarray()
    except InvalidInputError:
        raise
    except (tifffile.TiffFileError, ValueError, OSError, EOFError, IndexError) as err:
        raise InvalidInputError(f"TIFF file {p} is not a readable TIFF: {err}") from None
    meta: dict[str, Any]
    try:
        parsed = json.loads(description) if description else {}
        meta = parsed if isinstance(parsed, dict) else {"description": description}
    except json.JSONDecodeError:
        meta = {"description": description}
    return arr, meta
