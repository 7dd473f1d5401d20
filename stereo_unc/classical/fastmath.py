"""Elementwise ``exp``, ``log``, ``log1p``, ``power`` and ``minimum`` with a constant of float32 arrays through
OpenCV's vectorised kernels.

OpenCV's float32 kernels are several times faster than numpy's (whose ``log1p`` and ``minimum`` with a constant
are not vectorised), within 3e-7 relative (``exp``) and 2e-7 absolute (``log``) of the float64 values; ``min``
gives the same values. The moments of the MoG-EL maps (stereo_unc.mogel_maps) and the cue maps
(stereo_unc.classical.cues) are mostly these functions and call them from here. float32 arrays of any layout go
through OpenCV (so a value's result never depends on the chunk or the view it comes in); other dtypes, and arrays
too big for OpenCV's int32 sizes, go to numpy.
"""

from __future__ import annotations

import cv2
import numpy as np

#: the most values OpenCV takes in one call (its sizes are int32)
_MAX_VALUES = 2**31 - 1


def _as_2d(a: np.ndarray) -> np.ndarray:
    """C-contiguous float32 ``a`` viewed as one 2-D single-channel image (no copy)."""
    if a.ndim >= 2:
        return a.reshape(-1, a.shape[-1])
    return a.reshape(1, -1)


def _apply(fn_cv, fn_np, x: np.ndarray, out: np.ndarray | None) -> np.ndarray:
    """``fn(x)`` into ``out`` (None: a new array). float32 always goes through OpenCV (a strided ``x`` is copied
    first, a strided ``out`` filled from a copy), so a value's result does not depend on the array's layout."""
    if x.dtype != np.float32 or x.size == 0 or x.size > _MAX_VALUES:
        return fn_np(x, out=out) if out is not None else fn_np(x)
    src = np.ascontiguousarray(x)
    if out is not None and out.shape == x.shape and out.dtype == np.float32 and out.flags.c_contiguous:
        fn_cv(_as_2d(src), _as_2d(out))
        return out
    dst = np.empty(x.shape, np.float32)
    fn_cv(_as_2d(src), _as_2d(dst))
    if out is None:
        return dst
    np.copyto(out, dst)
    return out


def minimum(x: np.ndarray, c: float, out: np.ndarray | None = None) -> np.ndarray:
    """``np.minimum(x, c)`` for a constant ``c`` (float32: ``cv2.min``). Where ``x`` is NaN the result is NaN or
    ``c`` (OpenCV's vector lanes return ``c``): for NaN-free ``x`` only."""
    return _apply(lambda a, b: cv2.min(a, float(c), b), lambda a, out=None: np.minimum(a, c, out=out), x, out)


def exp(x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """``np.exp(x)`` (float32: OpenCV's kernel; 0 below about -87.3, inf above about 88.7, NaN stays NaN)."""
    return _apply(cv2.exp, np.exp, x, out)


def log(x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """``np.log(x)`` (float32: OpenCV's kernel; -inf at 0, NaN below 0)."""
    return _apply(cv2.log, np.log, x, out)


def power(x: np.ndarray, c: float) -> np.ndarray:
    """``x ** c`` of ``x > 0`` (float32: ``exp(c log x)`` by the kernels above, within about 1e-6 relative for
    ``|c log x| < 5``)."""
    if x.dtype != np.float32:
        return np.power(x, c)
    y = log(x)
    y *= np.float32(c)
    return exp(y, out=y)


def log1p(x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """``log(1 + x)`` of finite ``x > -1``: ``log(w) - ((w - 1) - x) / w`` with ``w = 1 + x`` rounded (the
    correction of the rounding in ``1 + x``; within 4e-7 relative of the float64 value, also for tiny ``x``)."""
    if x.dtype != np.float32:
        return np.log1p(x, out=out) if out is not None else np.log1p(x)
    one = np.float32(1.0)
    w = np.add(x, one)
    c = w - one
    c -= x
    c /= w
    log(w, out=w)
    return np.subtract(w, c, out=out) if out is not None else np.subtract(w, c, out=w)
