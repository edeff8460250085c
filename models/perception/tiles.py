"""Perspective tiles that cover the sphere, and boxes found on them taken back to the
sphere: footprints, spherical IoU, spherical non-maximum suppression.

A tile is a square pinhole view `Pi_persp(lon, lat, fov)` of the panorama from our own
crop code (`pipeline.geometry.perspective_crop`), so objects are not bent by the
equirectangular projection and one across the seam is whole in some tile. A box on a
tile is (x0, y0, x1, y1) in the tile's continuous pixels (pixel k spans [k, k + 1)).
On the sphere a box is its footprint: the cells of a coarse equirectangular grid
(`GRID_HEIGHT` rows) whose centre rays fall inside the box, in front of the tile's
camera. Footprints wrap across the seam by construction, and their IoU weighs each
cell by its solid angle (cos lat), so boxes from different tiles compare fairly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipeline.geometry import PinholeCamera, perspective_crop
from pipeline.geometry.equirect import pixel_grid_directions

#: Rows of the grid on which footprints are compared (columns: twice that); one cell
#: is 1.4 deg, finer than any box the detector keeps on an 800-pixel, 90-deg tile.
GRID_HEIGHT = 128


@dataclass(frozen=True)
class Tile:
    """One tile: its view direction and field of view (degrees), side (pixels) and camera."""

    lon_deg: float
    lat_deg: float
    fov_deg: float
    camera: PinholeCamera


def tile_directions(fov_deg: float, overlap: float) -> list[tuple[float, float]]:
    """(lon_deg, lat_deg) of tiles of horizontal field of view `fov_deg` that cover the
    sphere, neighbours overlapping by `overlap` of the field of view.

    Rings of latitude `k * step` (step = fov (1 - overlap)) up to the first that reaches
    a pole; each ring has as many tiles as its widest parallel (the one nearest the
    equator) needs at that step, the first tile at longitude 0, so the seam (lon +-180)
    falls inside a tile whenever a ring has an even count.
    """
    step = fov_deg * (1.0 - overlap)
    rings = [0.0]
    while rings[-1] + fov_deg / 2.0 < 90.0:
        rings.append(min(rings[-1] + step, 90.0))
    out = []
    for lat in sorted({-r for r in rings} | set(rings)):
        if abs(lat) >= 90.0:
            out.append((0.0, lat))
            continue
        widest = max(abs(lat) - fov_deg / 2.0, 0.0)
        n = max(1, math.ceil(360.0 * math.cos(math.radians(widest)) / step))
        out += [(((360.0 * k / n) + 180.0) % 360.0 - 180.0, lat) for k in range(n)]
    return out


def make_tiles(rgb: np.ndarray, fov_deg: float, overlap: float, side: int) -> list[tuple[Tile, np.ndarray]]:
    """The covering tiles of an (H, 2H, 3) uint8 panorama with their (side, side, 3) images."""
    out = []
    for lon, lat in tile_directions(fov_deg, overlap):
        image, camera = perspective_crop(rgb, lon, lat, fov_deg, side)
        out.append((Tile(lon, lat, fov_deg, camera), image))
    return out


def _grid() -> tuple[np.ndarray, np.ndarray]:
    d = pixel_grid_directions(GRID_HEIGHT)
    lat = np.pi * (0.5 - (np.arange(GRID_HEIGHT) + 0.5) / GRID_HEIGHT)
    weight = np.repeat(np.cos(lat)[:, None], 2 * GRID_HEIGHT, axis=1)
    return d.reshape(-1, 3), weight.reshape(-1)


_DIRS, _WEIGHT = _grid()


def footprint(box: np.ndarray, camera: PinholeCamera) -> np.ndarray:
    """(GRID_HEIGHT * 2 GRID_HEIGHT,) bool: the grid cells whose centre ray lands inside
    `box` (x0, y0, x1, y1 tile pixels) in front of `camera`."""
    uv, z = camera.project(_DIRS)
    x0, y0, x1, y1 = box
    with np.errstate(invalid="ignore"):
        return (z > 0) & (uv[:, 0] >= x0) & (uv[:, 0] <= x1) & (uv[:, 1] >= y0) & (uv[:, 1] <= y1)


def spherical_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Solid-angle IoU of two footprints (0 when both are empty)."""
    union = float(_WEIGHT[a | b].sum())
    return float(_WEIGHT[a & b].sum()) / union if union > 0 else 0.0


def box_centre_lonlat(box: np.ndarray, camera: PinholeCamera) -> tuple[float, float]:
    """(lon_deg, lat_deg) of the ray through the centre of `box` on `camera`."""
    x, y = (box[0] + box[2]) / 2.0, (box[1] + box[3]) / 2.0
    ray = np.array([(x - camera.K[0, 2]) / camera.K[0, 0], (y - camera.K[1, 2]) / camera.K[1, 1], 1.0])
    d = camera.c2w[:3, :3] @ ray
    d /= np.linalg.norm(d)
    return math.degrees(math.atan2(d[0], d[1])), math.degrees(math.asin(np.clip(d[2], -1.0, 1.0)))


def edge_margin(box: np.ndarray, side: int) -> float:
    """Smallest distance (share of the tile side) from `box` to the tile's border: 0 for
    a box the tile cuts, larger for one the tile holds well inside."""
    x0, y0, x1, y1 = box
    return float(min(x0, y0, side - x1, side - y1)) / side


def spherical_nms(footprints: list[np.ndarray], scores: np.ndarray, iou: float) -> list[list[int]]:
    """Greedy non-maximum suppression on the sphere: groups of detection indices, each
    group's first index the highest score, the others those it suppressed (spherical IoU
    above `iou`); groups best first."""
    order = list(np.argsort(-np.asarray(scores), kind="stable"))
    groups: list[list[int]] = []
    taken = np.zeros(len(order), bool)
    for i in order:
        if taken[i]:
            continue
        group = [int(i)]
        taken[i] = True
        for j in order:
            if not taken[j] and spherical_iou(footprints[i], footprints[j]) > iou:
                group.append(int(j))
                taken[j] = True
        groups.append(group)
    return groups
