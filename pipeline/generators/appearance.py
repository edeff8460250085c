"""Appearance descriptors of a silhouette and its colours, the same for a library
render and an instance crop, so the two compare cell by cell.

By default the silhouette's bounding box is centred in a square whose side is the
box's longer side (so the aspect ratio stays in the picture); the square is
area-resampled to a `grid` x `grid` coverage map and a `colour_grid` x `colour_grid`
map of mean colours in CIE Lab (perceptual: a Euclidean step is about one
just-noticeable difference). Colours are coarser than the silhouette because they are
compared where both silhouettes overlap, which a pixel of misalignment already shifts.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.errors import Pano3DError

GRID = 32
COLOUR_GRID = 12


@dataclass(frozen=True)
class Appearance:
    """One view's descriptor.

    silhouette (grid, grid) float32 coverage in [0, 1]; weight (grid, grid) float32:
    1 where the silhouette is known, 0 where an occluder hides it or the square leaves
    the image; lab (cg, cg, 3) float32 mean Lab colour per cell (L in [0, 100]), 0
    where empty; cover (cg, cg) float32 coverage of the colour cells; square
    (x, y, side): the described square in source pixels (top-left corner, side).
    """

    silhouette: np.ndarray
    weight: np.ndarray
    lab: np.ndarray
    cover: np.ndarray
    square: tuple[int, int, int]

    @property
    def side_px(self) -> float:
        return float(self.square[2])


def mask_box(mask: np.ndarray) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1), half-open pixel box of a (h, w) bool mask."""
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    if len(rows) == 0:
        raise Pano3DError("the instance mask is empty in its crop; check the mask file")
    return int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1


def box_square(box: tuple[int, int, int, int]) -> tuple[int, int, int]:
    """(x, y, side) of the square of side max(box sides) centred on the box."""
    x0, y0, x1, y1 = box
    side = max(x1 - x0, y1 - y0)
    return (x0 + x1 - side) // 2, (y0 + y1 - side) // 2, side


def region(image: np.ndarray, x: int, y: int, w: int, h: int) -> np.ndarray:
    """image[y:y+h, x:x+w] with zeros where the region leaves the image."""
    H, W = image.shape[:2]
    out = np.zeros((h, w) + image.shape[2:], dtype=image.dtype)
    sx0, sy0, sx1, sy1 = max(x, 0), max(y, 0), min(x + w, W), min(y + h, H)
    if sx1 > sx0 and sy1 > sy0:
        out[sy0 - y : sy1 - y, sx0 - x : sx1 - x] = image[sy0:sy1, sx0:sx1]
    return out


def resize(image: np.ndarray, width: int, height: int | None = None) -> np.ndarray:
    """Area resampling (the mean over each output cell) to width x height, float32."""
    return cv2.resize(
        np.ascontiguousarray(image, dtype=np.float32), (width, height or width), interpolation=cv2.INTER_AREA
    )


def rgb_to_lab(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) sRGB in [0, 1] -> (..., 3) float32 CIE Lab (D65), L in [0, 100]."""
    flat = np.clip(np.asarray(rgb, dtype=np.float32).reshape(-1, 1, 3), 0.0, 1.0)
    return cv2.cvtColor(flat, cv2.COLOR_RGB2Lab).reshape(np.shape(rgb))


def mean_lab(alpha: np.ndarray, colour: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """(size, size, 3) mean Lab colour under (h, w) coverage `alpha` of (h, w, 3) colours
    in [0, 1] (0 where nothing is covered), and the (size, size) coverage."""
    cover = resize(alpha, size)
    mean = resize(colour * alpha[..., None], size) / np.maximum(cover, 1e-6)[..., None]
    return np.where(cover[..., None] > 1e-3, rgb_to_lab(mean), 0.0).astype(np.float32), cover


def unit_colour(rgb: np.ndarray) -> np.ndarray:
    """uint8 or float colours -> float32 in [0, 1]."""
    rgb = np.asarray(rgb)
    return rgb.astype(np.float32) / (255.0 if rgb.dtype == np.uint8 else 1.0)


def describe(
    alpha: np.ndarray,
    rgb: np.ndarray,
    known: np.ndarray | None = None,
    *,
    grid: int = GRID,
    colour_grid: int = COLOUR_GRID,
    square: tuple[int, int, int] | None = None,
) -> Appearance:
    """Descriptor of one view.

    alpha (h, w) float coverage in [0, 1] (a bool mask works); rgb (h, w, 3) float in
    [0, 1] or uint8; known (h, w) bool, False where an occluder hides what is behind
    it (None: everything known). square (x, y, side): the square to describe, default
    the one around the box of alpha > 0.5.
    """
    alpha = np.asarray(alpha, dtype=np.float32)
    x, y, side = square if square is not None else box_square(mask_box(alpha > 0.5))
    a = region(alpha, x, y, side, side)
    known_f = np.ones_like(alpha) if known is None else known.astype(np.float32)
    weight = resize(region(known_f, x, y, side, side), grid)
    lab, cover = mean_lab(a, region(unit_colour(rgb), x, y, side, side), colour_grid)
    return Appearance(resize(a, grid), weight, lab, cover, (x, y, side))


def relief(
    depth: np.ndarray, mask: np.ndarray, square: tuple[int, int, int], side: float, grid: int
) -> tuple[np.ndarray, np.ndarray]:
    """Depth relief of a view in its descriptor square: (grid, grid) mean of
    (z - median z) / side over the mask's pixels in each cell (0 where empty), and the
    (grid, grid) coverage. `side` is the square's side in the units of z, so the relief
    is in units of the object's size: the same for an asset render and a metric crop."""
    mask = np.asarray(mask, bool) & np.isfinite(depth)
    z = np.where(mask, depth, 0.0).astype(np.float32)
    rel = np.where(mask, (z - float(np.median(z[mask]))) / max(side, 1e-9), 0.0).astype(np.float32)
    x, y, s = square
    a = region(mask.astype(np.float32), x, y, s, s)
    cover = resize(a, grid)
    mean = resize(region(rel, x, y, s, s), grid) / np.maximum(cover, 1e-6)
    return np.where(cover > 1e-3, mean, 0.0).astype(np.float32), cover
