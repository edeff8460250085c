"""Decoding image files (or uploaded bytes) into arrays, with errors a user can act on.

OpenCV decodes every raster input (PNG 8/16-bit, JPEG, WebP, TIFF, Radiance HDR, and
OpenEXR where the installed build has it) with IMREAD_UNCHANGED, so bit depth, alpha
and greyscale reach the caller as stored; EXIF orientation is deliberately not applied
(an equirectangular panorama is never rotated by its camera's tag).
"""

from __future__ import annotations

import os
from pathlib import Path

# OpenCV decodes EXR only when this is set before its first EXR read; builds without the
# codec ignore it.
os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from pipeline.errors import Pano3DError  # noqa: E402

#: A file on disk, or the bytes of an uploaded file.
ImageSource = str | Path | bytes

_EXR_MAGIC = b"\x76\x2f\x31\x01"


def source_name(source: ImageSource) -> str:
    """How messages refer to a source: its path, or "upload" for bytes."""
    return "upload" if isinstance(source, (bytes, bytearray, memoryview)) else str(source)


def read_bytes(source: ImageSource, what: str) -> bytes:
    """The raw bytes of a file or upload; `what` ("panorama", "mask", ...) names it in errors."""
    if isinstance(source, (bytes, bytearray, memoryview)):
        return bytes(source)
    path = Path(source)
    if path.is_dir():
        raise Pano3DError(f"{what} {path} is a folder; give the image file itself")
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise Pano3DError(f"{what} {path} does not exist; check the path") from None
    except OSError as exc:
        raise Pano3DError(f"{what} {path} cannot be read ({exc.strerror}); check its permissions") from None


def decode_image(source: ImageSource, what: str) -> np.ndarray:
    """Decode an image as stored.

    Returns:
        (H, W) or (H, W, C) array, C in {2, 3, 4} in RGB(A) order; dtype uint8, uint16
        or float32 (EXR, HDR) as in the file.

    Raises:
        Pano3DError: missing file, or bytes that are not a readable image.
    """
    data = read_bytes(source, what)
    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    except cv2.error:  # e.g. an image over OpenCV's pixel limit or a corrupt header
        img = None
    if img is None:
        if data[:4] == _EXR_MAGIC:
            raise Pano3DError(
                f"{what} {source_name(source)} is OpenEXR, which this OpenCV build cannot read; "
                "convert it to a 16-bit PNG (or .npy for depth)"
            )
        raise Pano3DError(
            f"{what} {source_name(source)} is not an image that can be read; "
            "save it as PNG or JPEG (WebP, TIFF and EXR also work)"
        )
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    elif img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA)
    return img


def aspect_deviation(height: int, width: int) -> float:
    """Relative deviation of width / height from the equirectangular 2:1."""
    return abs(width / (2.0 * height) - 1.0)


def resize_nearest(img: np.ndarray, height: int, width: int) -> np.ndarray:
    """Nearest-neighbour resize of an (h, w) bool mask or float32 depth map (dtype kept)."""
    src = img.view(np.uint8) if img.dtype == np.bool_ else img
    out = cv2.resize(src, (width, height), interpolation=cv2.INTER_NEAREST)
    return out.astype(img.dtype, copy=False)
