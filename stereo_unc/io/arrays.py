"""NumPy ``.npy`` arrays, written atomically and read without pickle."""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np

from stereo_unc.errors import InvalidInputError
from stereo_unc.io.atomic import atomic_write_bytes
from stereo_unc.io.images import read_file_bytes

__all__ = ["encode_npy", "read_npy", "write_npy"]


def encode_npy(arr: np.ndarray) -> bytes:
    """``arr`` as the bytes of a ``.npy`` file (no pickle: object arrays are refused with ValueError)."""
    a = np.asarray(arr)
    if a.dtype.hasobject:
        raise ValueError("write_npy refuses object arrays (they would need pickle)")
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


def write_npy(path: str | os.PathLike[str], arr: np.ndarray, overwrite: bool = False) -> Path:
    """Write ``arr`` as ``.npy`` (no pickle: object arrays are refused with ValueError), atomically."""
    return atomic_write_bytes(path, encode_npy(arr), overwrite)


def read_npy(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a ``.npy`` file with ``allow_pickle=False``.

    Raises:
        InputNotFoundError: missing, directory or unreadable.
        InvalidInputError: empty, not an NPY file, truncated, or holding pickled objects.
    """
    p = Path(path)
    data = read_file_bytes(p, "NPY file")
    if not data.startswith(b"\x93NUMPY"):
        raise InvalidInputError(f"NPY file {p} is not a NumPy .npy file (bad magic)")
    try:
        return np.load(io.BytesIO(data), allow_pickle=False)
    except ValueError as err:
        msg = str(err)
        if "pickle" in msg.lower():
            raise InvalidInputError(f"NPY file {p} holds pickled objects, refused for safety") from None
        raise InvalidInputError(f"NPY file {p} is corrupt or truncated: {msg}") from None
    except (EOFError, OSError) as err:
        raise InvalidInputError(f"NPY file {p} is corrupt or truncated: {err}") from None
