"""The rule for ray-length depth values, shared by the pipeline's depth loader and the
API's check of an upload before it is queued. numpy only, so the API can apply the
same rule without loading OpenCV or the pipeline's readers."""

from __future__ import annotations

from pathlib import Path
from typing import IO

import numpy as np

from pipeline.errors import Pano3DError


def npy_depth(source: str | Path | IO[bytes], what: str) -> np.ndarray:
    """The float array (metres) of a depth .npy file or stream, for `checked_depth`.

    Raises Pano3DError: not a readable .npy array, or not float values.
    """
    try:
        arr = np.load(source, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise Pano3DError(
            f"{what} is not a readable .npy array ({exc}); save it with numpy.save as float32 metres"
        ) from None
    if not np.issubdtype(arr.dtype, np.floating):
        raise Pano3DError(
            f"{what} holds {arr.dtype} values; .npy depth must be float metres (divide "
            "millimetres by 1000 and save as float32)"
        )
    return arr


def checked_depth(arr: np.ndarray, what: str) -> np.ndarray:
    """(H, W) float32 ray lengths in metres, NaN unknown, from a decoded depth array
    ((H, W) or (H, W, 1)); 0 and non-finite values become NaN.

    what: how messages name the file ("depth d.npy").
    Raises Pano3DError: not one value per pixel, negative values, or no valid value at all.
    """
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[..., 0]
    if arr.ndim != 2:
        raise Pano3DError(f"{what} has shape {arr.shape}; depth must be one (H, 2H) value per panorama pixel")
    depth = arr.astype(np.float32)
    depth[~np.isfinite(depth) | (depth == 0)] = np.nan
    if np.any(depth < 0):  # NaN compares False
        raise Pano3DError(
            f"{what} has {int(np.sum(depth < 0))} negative values (min {np.nanmin(depth):.3f}); depth "
            "is the ray length in metres, >= 0 - mark unknown pixels with NaN or 0"
        )
    if np.all(np.isnan(depth)):
        raise Pano3DError(no_valid_value(what))
    return depth


def no_valid_value(what: str) -> str:
    """The refusal of a depth map without any valid value."""
    return (
        f"{what} has no valid value (every pixel is 0, NaN or infinite); send a depth map with "
        "measured ray lengths, or leave depth out"
    )
