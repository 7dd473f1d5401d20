"""Reading and writing ordinary images (PNG, JPEG, PPM/PGM, BMP, TIFF, WebP).

Everything is read into memory first and checked before OpenCV decodes it: a PNG must have an
intact chunk structure up to IEND (lengths and CRCs), and a JPEG must have an end-of-image marker
after its last scan. OpenCV 5.1 itself returns a half-grey picture for a truncated JPEG, and prints
libpng noise for a truncated PNG, so these checks give the user one clear error instead.
"""

from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np

from stereo_unc.errors import InputNotFoundError, InvalidInputError, SizeMismatchError
from stereo_unc.io.atomic import atomic_write_bytes

__all__ = [
    "read_image",
    "read_image_raw",
    "read_pair",
    "write_png",
    "read_file_bytes",
    "encode_png",
    "image_format",
    "image_size",
    "SUPPORTED_IMAGE_FORMATS",
]

SUPPORTED_IMAGE_FORMATS = ("PNG", "JPEG", "PPM/PGM/PBM/PAM", "BMP", "TIFF", "WebP")

_PNG_SIG = b"\x89PNG\r\n\x1a\n"


def read_file_bytes(path: str | os.PathLike[str], what: str = "input file") -> bytes:
    """Read a whole file, raising :class:`InputNotFoundError` when missing, a directory or unreadable
    and :class:`InvalidInputError` when it is empty."""
    p = Path(path)
    if not p.exists():
        raise InputNotFoundError(f"{what} not found: {p}")
    if p.is_dir():
        raise InputNotFoundError(f"{what} {p} is a directory, expected a file")
    try:
        data = p.read_bytes()
    except PermissionError:
        raise InputNotFoundError(f"{what} {p} is not readable (permission denied)") from None
    except OSError as err:
        raise InputNotFoundError(f"{what} {p} cannot be read: {err.strerror or err}") from None
    if not data:
        raise InvalidInputError(f"{what} {p} is empty (0 bytes)")
    return data


def image_format(data: bytes) -> str | None:
    """Name of the image format from the file's leading bytes, or None when not recognised."""
    if data.startswith(_PNG_SIG):
        return "PNG"
    if data.startswith(b"\xff\xd8\xff"):
        return "JPEG"
    if data.startswith(b"BM"):
        return "BMP"
    if data[0:1] == b"P" and len(data) >= 3 and data[1:2] in b"1234567" and data[2:3].isspace():
        return "PNM"
    if data.startswith((b"II*\x00", b"MM\x00*")):
        return "TIFF"
    if data.startswith(b"RIFF") and data[8:12] == b"WEBP":
        return "WEBP"
    if data.startswith((b"Pf", b"PF")):
        return "PFM"
    return None


def image_size(path: str | os.PathLike[str]) -> tuple[int, int]:
    """(width, height) from the file header only: a PNG's IHDR directly, other formats through Pillow (header
    only too), else a full decode. A huge image is never decoded here (the memory check reads this first).

    Raises what :func:`read_image` raises when the header cannot be read."""
    p = Path(path)
    try:
        with open(p, "rb") as fh:
            head = fh.read(24)
    except OSError:
        head = b""
    if head.startswith(_PNG_SIG) and len(head) == 24 and head[12:16] == b"IHDR":
        w, h = struct.unpack(">II", head[16:24])
        if w > 0 and h > 0:
            return int(w), int(h)
    try:
        import warnings

        from PIL import Image

        old_limit = Image.MAX_IMAGE_PIXELS
        Image.MAX_IMAGE_PIXELS = None  # only the header is read: a huge image must reach the memory check
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                with Image.open(p) as im:
                    return im.size
        finally:
            Image.MAX_IMAGE_PIXELS = old_limit
    except Exception:  # noqa: BLE001 - unreadable headers are reported by the real reader
        a = read_image(p)
        return a.shape[1], a.shape[0]


def _check_png(data: bytes, p: Path) -> None:
    """Walk the PNG chunks; raise InvalidInputError for a truncated or corrupt file."""
    pos = len(_PNG_SIG)
    n = len(data)
    seen_ihdr = False
    while True:
        if pos + 8 > n:
            raise InvalidInputError(f"image {p} is a truncated PNG (file ends before the IEND chunk)")
        length, ctype = struct.unpack(">I4s", data[pos : pos + 8])
        end = pos + 12 + length
        if end > n:
            raise InvalidInputError(
                f"image {p} is a truncated PNG ({ctype.decode('latin-1')} chunk needs {end} bytes, "
                f"file has {n})"
            )
        (crc,) = struct.unpack(">I", data[pos + 8 + length : end])
        if zlib.crc32(data[pos + 4 : pos + 8 + length]) != crc:
            name = ctype.decode("latin-1")
            raise InvalidInputError(f"image {p} is a corrupt PNG (CRC mismatch in {name} chunk)")
        if not seen_ihdr:
            if ctype != b"IHDR":
                raise InvalidInputError(f"image {p} is a corrupt PNG (first chunk is not IHDR)")
            seen_ihdr = True
        if ctype == b"IEND":
            return
        pos = end


def _check_jpeg(data: bytes, p: Path) -> None:
    """A complete JPEG has an EOI marker (FF D9) after the start of its last scan (FF DA)."""
    last_sos = data.rfind(b"\xff\xda")
    if last_sos < 0:
        raise InvalidInputError(f"image {p} is a truncated JPEG (no image scan)")
    if data.rfind(b"\xff\xd9") < last_sos:
        raise InvalidInputError(f"image {p} is a truncated JPEG (no end-of-image marker)")


@contextmanager
def _quiet_opencv() -> Iterator[None]:
    """Silence OpenCV's own log lines while decoding (errors are reported by us instead)."""
    try:
        old = cv2.utils.logging.getLogLevel()
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    except Exception:  # pragma: no cover - logging API absent in some builds
        yield
        return
    try:
        yield
    finally:
        cv2.utils.logging.setLogLevel(old)


def _decode_checked(data: bytes, p: Path, what: str) -> np.ndarray:
    fmt = image_format(data)
    if fmt is None:
        head = data[:16]
        kind = "a text file" if all(32 <= b < 127 or b in (9, 10, 13) for b in head) else "unrecognised data"
        raise InvalidInputError(
            f"{what} {p} is not an image ({kind}; supported: {', '.join(SUPPORTED_IMAGE_FORMATS)})"
        )
    if fmt == "PFM":
        raise InvalidInputError(f"{what} {p} is a PFM float map, not an image (use read_pfm)")
    if fmt == "PNG":
        _check_png(data, p)
    elif fmt == "JPEG":
        _check_jpeg(data, p)
    with _quiet_opencv():
        try:
            arr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
        except cv2.error:
            arr = None
    if arr is None or arr.size == 0:
        raise InvalidInputError(f"{what} {p} could not be decoded as {fmt} (truncated or corrupt file)")
    return arr


def read_image_raw(path: str | os.PathLike[str], what: str = "image") -> np.ndarray:
    """Decode an image file unchanged: OpenCV channel order (BGR/BGRA), native bit depth.

    Same checks and errors as :func:`read_image`; used by the KITTI disparity and mask readers.
    """
    p = Path(path)
    return _decode_checked(read_file_bytes(p, what), p, what)


def _to_uint8(arr: np.ndarray, p: Path) -> np.ndarray:
    if arr.dtype == np.uint8:
        return arr
    if arr.dtype == np.uint16:
        # round(x / 257): 257 is odd, so x / 257 is never exactly half-way.
        return ((arr.astype(np.uint32) + 128) // 257).astype(np.uint8)
    raise InvalidInputError(f"image {p} has unsupported sample type {arr.dtype} (expected 8 or 16 bit)")


def read_image(path: str | os.PathLike[str]) -> np.ndarray:
    """Read an image as uint8 RGB ``[H, W, 3]``.

    Accepts PNG, JPEG, PPM/PGM, BMP (and TIFF / WebP) with 8 or 16 bits per sample, grey, grey+alpha,
    RGB or RGBA. 16-bit samples are scaled to 8 bit by ``round(v / 257)``, grey is replicated into
    three channels and alpha is dropped. EXIF orientation is NOT applied (a rotated stereo image
    would no longer be rectified).

    Raises:
        InputNotFoundError: the file is missing, a directory or unreadable.
        InvalidInputError: empty, truncated, corrupt or not an image.
    """
    p = Path(path)
    arr = read_image_raw(p)
    arr = _to_uint8(arr, p)
    if arr.ndim == 2:
        arr = arr[:, :, None]
    if arr.ndim != 3:
        raise InvalidInputError(f"image {p} has unsupported shape {arr.shape}")
    c = arr.shape[2]
    if c in (1, 2):  # grey, grey + alpha
        rgb = np.repeat(arr[:, :, :1], 3, axis=2)
    elif c in (3, 4):  # BGR, BGRA
        rgb = arr[:, :, 2::-1]
    else:
        raise InvalidInputError(f"image {p} has {c} channels (expected 1 to 4)")
    return np.ascontiguousarray(rgb)


def read_pair(left: str | os.PathLike[str], right: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    """Read a rectified stereo pair as two uint8 RGB arrays of the same shape.

    Raises :class:`SizeMismatchError` when the two images differ in size.
    """
    lft = read_image(left)
    rgt = read_image(right)
    if lft.shape != rgt.shape:
        raise SizeMismatchError(
            f"left image {left} is {lft.shape[1]}x{lft.shape[0]} but right image {right} is "
            f"{rgt.shape[1]}x{rgt.shape[0]}"
        )
    return lft, rgt


#: ``png_filter`` names of :func:`encode_png` (PNG row filters; None: libpng's adaptive choice per row)
PNG_FILTERS = {"none": cv2.IMWRITE_PNG_FILTER_NONE, "sub": cv2.IMWRITE_PNG_FILTER_SUB,
               "up": cv2.IMWRITE_PNG_FILTER_UP, "avg": cv2.IMWRITE_PNG_FILTER_AVG,
               "paeth": cv2.IMWRITE_PNG_FILTER_PAETH}


def encode_png(arr: np.ndarray, compression: int = 3, png_filter: str | None = None) -> bytes:
    """Encode a uint8/uint16 grey ``[H,W]`` / ``[H,W,1]``, RGB or RGBA array (RGB order) as PNG bytes.

    ``compression``: zlib level 0-9. ``png_filter``: one row filter for every row (a key of
    :data:`PNG_FILTERS`) instead of libpng's adaptive choice, which tries all five on every row: ``"none"``
    encodes the colourised outputs about twice as fast for 3-6 % larger files."""
    a = np.asarray(arr)
    if a.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"PNG data must be uint8 or uint16, got {a.dtype}")
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.ndim == 3 and a.shape[2] == 3:
        a = a[:, :, ::-1]
    elif a.ndim == 3 and a.shape[2] == 4:
        a = a[:, :, [2, 1, 0, 3]]
    elif a.ndim != 2:
        raise ValueError(f"PNG data must be [H,W], [H,W,1], [H,W,3] or [H,W,4], got shape {a.shape}")
    if a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(f"cannot write an empty image of shape {a.shape}")
    params = [cv2.IMWRITE_PNG_COMPRESSION, int(compression)]
    if png_filter is not None:
        if png_filter not in PNG_FILTERS:
            raise ValueError(f"png_filter must be one of {', '.join(PNG_FILTERS)}, got {png_filter!r}")
        params += [cv2.IMWRITE_PNG_FILTER, PNG_FILTERS[png_filter]]
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(a), params)
    if not ok:  # pragma: no cover - OpenCV refuses only on bad input, caught above
        raise ValueError(f"OpenCV could not encode an array of shape {a.shape} as PNG")
    return buf.tobytes()


def write_png(
    path: str | os.PathLike[str], arr: np.ndarray, overwrite: bool = False, compression: int = 3,
    png_filter: str | None = None,
) -> Path:
    """Write a uint8 or uint16 grey / RGB / RGBA array (RGB order in memory) as PNG, atomically
    (``compression``, ``png_filter``: see :func:`encode_png`).

    Raises :class:`~stereo_unc.errors.OutputExistsError` when ``path`` exists and not ``overwrite``.
    """
    return atomic_write_bytes(path, encode_png(arr, compression, png_filter), overwrite)
