"""Loading panorama depth (conventions section 2): ray length in metres, NaN unknown.

Accepted files: 16-bit PNG in millimetres (0 = unknown), .npy float metres, .exr float
metres (where the OpenCV build reads EXR). In float files NaN, +-inf and 0 are unknown
(a ray length of 0 is no measurement). Depth of another size than the panorama is
resized with nearest-neighbour (never blended across object edges) and a warning.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.depth_values import checked_depth, npy_depth
from pipeline.errors import Pano3DError
from pipeline.io.images import aspect_deviation, decode_image, resize_nearest


def _read_npy(path: Path) -> np.ndarray:
    if not path.exists():
        raise Pano3DError(f"depth {path} does not exist; check the path")
    return npy_depth(path, f"depth {path}")


def _read_image_depth(path: Path) -> np.ndarray:
    img = decode_image(path, "depth")
    if (
        img.ndim == 3
        and img.shape[2] > 1
        and not all(np.array_equal(img[..., 0], img[..., c]) for c in range(1, img.shape[2]))
    ):
        raise Pano3DError(
            f"depth {path} has {img.shape[2]} different channels; depth must be a single-channel "
            "image (16-bit PNG in millimetres)"
        )
    img = img[..., 0] if img.ndim == 3 else img
    if img.dtype == np.uint16:
        return np.where(img == 0, np.nan, img.astype(np.float32) / 1000.0)
    if img.dtype in (np.float32, np.float64):
        return img
    raise Pano3DError(
        f"depth {path} is a {img.dtype} image; 8 bits cannot hold millimetres - save a 16-bit "
        "PNG in millimetres (0 = unknown) or a .npy in metres"
    )


def load_depth(
    source: str | Path, shape: tuple[int, int], *, aspect_tolerance: float = 0.01
) -> tuple[np.ndarray, list[str]]:
    """Read panorama depth and fit it to the panorama.

    Args:
        source: .png (16-bit mm), .npy (float m) or .exr (float m).
        shape: the panorama's (H, 2H).
    Returns:
        (H, 2H) float32 ray length in metres, NaN unknown; and warnings.
    Raises:
        Pano3DError: unreadable file, wrong dtype or dimensions, negative values, no
            valid value at all, or an aspect that cannot be the panorama's.
    """
    path = Path(source)
    arr = _read_npy(path) if path.suffix.lower() == ".npy" else _read_image_depth(path)
    depth = checked_depth(arr, f"depth {path}")
    H, W = shape
    warnings = []
    if depth.shape != (H, W):
        h, w = depth.shape
        if aspect_deviation(h, w) > aspect_tolerance:
            raise Pano3DError(
                f"depth {path} is {w} x {h} pixels but the panorama is {W} x {H}; depth must be an "
                "equirectangular 2:1 map of the same view"
            )
        depth = resize_nearest(depth, H, W)
        warnings.append(f"depth {path} is {w} x {h} pixels; resized to the panorama's {W} x {H} (nearest)")
    return depth, warnings
