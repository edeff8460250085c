"""Depth conversions and back-projection (conventions sections 2-3).

Panorama depth is ray length in metres; pinhole depth is z-depth (along the optical
axis). 0, inf and NaN mean unknown and back-project to NaN points.
"""

from __future__ import annotations

import numpy as np

from pipeline.geometry.camera import PinholeCamera
from pipeline.geometry.equirect import pixel_grid_directions


def _valid(depth: np.ndarray) -> np.ndarray:
    out: np.ndarray = np.isfinite(depth) & (depth > 0)
    return out


def ray_length_to_zdepth(ray_length: np.ndarray, camera: PinholeCamera) -> np.ndarray:
    """(H, W) ray-length depth of a pinhole view -> (H, W) z-depth."""
    rays = camera.pixel_rays()
    out: np.ndarray = np.asarray(ray_length, dtype=np.float64) / np.linalg.norm(rays, axis=-1)
    return out


def zdepth_to_ray_length(zdepth: np.ndarray, camera: PinholeCamera) -> np.ndarray:
    """(H, W) z-depth of a pinhole view -> (H, W) ray length."""
    rays = camera.pixel_rays()
    out: np.ndarray = np.asarray(zdepth, dtype=np.float64) * np.linalg.norm(rays, axis=-1)
    return out


def backproject_equirect(depth: np.ndarray, c2w: np.ndarray | None = None) -> np.ndarray:
    """(H, 2H) ray-length panorama depth -> (H, 2H, 3) world points (NaN where unknown).

    `c2w` (4,4) is the panorama-to-world pose (identity for the single-panorama world frame).
    """
    depth = np.asarray(depth, dtype=np.float64)
    H, W = depth.shape
    if W != 2 * H:
        raise ValueError(f"equirectangular depth must be H x 2H, got {H} x {W}")
    d = pixel_grid_directions(H)
    pts = d * np.where(_valid(depth), depth, np.nan)[..., None]
    if c2w is not None:
        c2w = np.asarray(c2w, dtype=np.float64)
        pts = pts @ c2w[:3, :3].T + c2w[:3, 3]
    return pts


def backproject_pinhole(zdepth: np.ndarray, camera: PinholeCamera) -> np.ndarray:
    """(H, W) z-depth of a pinhole view -> (H, W, 3) world points (NaN where unknown)."""
    zdepth = np.asarray(zdepth, dtype=np.float64)
    if zdepth.shape != (camera.height, camera.width):
        raise ValueError(f"depth is {zdepth.shape}, camera is {camera.height} x {camera.width}")
    cam_pts = camera.pixel_rays() * np.where(_valid(zdepth), zdepth, np.nan)[..., None]
    out: np.ndarray = cam_pts @ camera.c2w[:3, :3].T + camera.c2w[:3, 3]
    return out
