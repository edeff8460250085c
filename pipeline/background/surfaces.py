"""Where rays from the panorama centre meet a room layout: ray length, surface, normal.

A `Layout` (pipeline.scene) is a prism in the world frame (conventions 1): floor
z = -h (h = camera_height), ceiling z = ceiling_height - h, one vertical wall over
each edge polygon[k] -> polygon[k + 1] of the counter-clockwise floor polygon. The
camera (the origin) is inside it, so every ray leaves through exactly one surface.

Surface ids: FLOOR = 0, CEILING = 1, wall k = WALL0 + k.
"""

from __future__ import annotations

import numpy as np

from pipeline.errors import Pano3DError
from pipeline.geometry.equirect import pixel_grid_lonlat
from pipeline.scene import Layout

FLOOR, CEILING, WALL0 = 0, 1, 2
#: Rays handled per block (bounds the (rays x edges) temporaries).
_BLOCK = 1 << 16


def check_layout(layout: Layout) -> tuple[np.ndarray, float, float]:
    """(N, 2) CCW polygon, floor z and ceiling z of a complete layout, or a Pano3DError."""
    if layout.polygon is None or layout.ceiling_height is None:
        raise Pano3DError(
            f"layout from {layout.source or 'an unknown source'} has no floor polygon or no ceiling "
            "height; use background.layout=estimate or box to get a complete one"
        )
    polygon = np.asarray(layout.polygon, dtype=np.float64)
    if polygon.ndim != 2 or polygon.shape[1] != 2 or len(polygon) < 3:
        raise Pano3DError(f"layout polygon must be (N >= 3, 2) world x-y metres, got shape {polygon.shape}")
    if layout.ceiling_height <= layout.camera_height or layout.camera_height <= 0:
        raise Pano3DError(
            f"layout ceiling height {layout.ceiling_height:.2f} m must exceed the camera height "
            f"{layout.camera_height:.2f} m > 0"
        )
    return polygon, -float(layout.camera_height), float(layout.ceiling_height - layout.camera_height)


def wall_hits(polygon: np.ndarray, directions_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First wall hit of horizontal rays from the origin.

    polygon (N, 2) world x-y; directions_xy (M, 2) unit horizontal directions.
    Returns the distance (M,) to the nearest edge the ray crosses (inf if none: the
    origin is outside) and that edge's index (M,) (-1 if none).
    """
    a = polygon
    e = np.roll(polygon, -1, axis=0) - polygon  # (N, 2) edge vectors
    dist = np.full(len(directions_xy), np.inf)
    edge = np.full(len(directions_xy), -1, np.int64)
    cross_ae = a[:, 0] * e[:, 1] - a[:, 1] * e[:, 0]  # (N,)
    for start in range(0, len(directions_xy), _BLOCK):
        d = directions_xy[start : start + _BLOCK]
        # r d = a + s e  ->  r = (a x e) / (d x e), s = (a x d) / (d x e)
        den = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            r = cross_ae[None, :] / den
            s = (a[None, :, 0] * d[:, None, 1] - a[None, :, 1] * d[:, None, 0]) / den
        ok = (np.abs(den) > 1e-12) & (r > 0) & (s >= -1e-9) & (s <= 1 + 1e-9)
        r = np.where(ok, r, np.inf)
        k = np.argmin(r, axis=1)
        best = r[np.arange(len(d)), k]
        dist[start : start + _BLOCK] = best
        edge[start : start + _BLOCK] = np.where(np.isfinite(best), k, -1)
    return dist, edge


def wall_normals(polygon: np.ndarray) -> np.ndarray:
    """(N, 3) inward unit normals of the walls of a CCW polygon (interior on the left)."""
    e = np.roll(polygon, -1, axis=0) - polygon
    n = np.stack([-e[:, 1], e[:, 0], np.zeros(len(e))], axis=1)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def surface_normals(layout: Layout, surface: np.ndarray) -> np.ndarray:
    """(...) surface ids -> (..., 3) unit normals pointing into the room."""
    polygon, _, _ = check_layout(layout)
    table = np.concatenate([[[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]], wall_normals(polygon)])
    return table[np.asarray(surface)]


def _combine(
    r_wall: np.ndarray, wall: np.ndarray, cos_lat: np.ndarray, sin_lat: np.ndarray, floor_z: float, ceiling_z: float
) -> tuple[np.ndarray, np.ndarray]:
    """Ray length and surface id from the horizontal wall distance and the ray's latitude."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t_wall = np.where(cos_lat > 1e-12, r_wall / cos_lat, np.inf)
        t_cap = np.where(sin_lat < 0, floor_z / sin_lat, np.where(sin_lat > 0, ceiling_z / sin_lat, np.inf))
    cap = t_cap < t_wall
    t = np.where(cap, t_cap, t_wall)
    surface = np.where(cap, np.where(sin_lat < 0, FLOOR, CEILING), WALL0 + wall)
    if not np.all(np.isfinite(t)):
        raise Pano3DError(
            "the camera (the origin) is outside the layout's floor polygon; a panorama's layout "
            "must enclose its optical centre"
        )
    return t, surface.astype(np.int64)


def ray_lengths(layout: Layout, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3) unit world directions -> ray length (M,) metres and surface id (M,)."""
    polygon, floor_z, ceiling_z = check_layout(layout)
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    cos_lat = np.hypot(d[:, 0], d[:, 1])
    horizontal = d[:, :2] / np.where(cos_lat > 1e-12, cos_lat, 1.0)[:, None]
    r_wall, wall = wall_hits(polygon, horizontal)
    return _combine(r_wall, wall, cos_lat, d[:, 2], floor_z, ceiling_z)


def layout_depth(layout: Layout, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Ray-length depth (height, 2 height) float32 metres of the empty layout seen from
    the panorama centre, and the (height, 2 height) int64 surface id of every pixel."""
    polygon, floor_z, ceiling_z = check_layout(layout)
    lon, lat = pixel_grid_lonlat(height)
    # The wall distance depends on the longitude alone: one ray per column.
    r_wall, wall = wall_hits(polygon, np.stack([np.sin(lon), np.cos(lon)], axis=1))
    t, surface = _combine(
        r_wall[None, :], wall[None, :], np.cos(lat)[:, None], np.sin(lat)[:, None], floor_z, ceiling_z
    )
    return t.astype(np.float32), surface
