"""Background Gaussians from the inpainted panorama and the background depth (the
paper's Flash3D-style background, built directly from depth instead of a network).

One Gaussian per direction of a Fibonacci sphere with as many points as a panorama
of `height` rows has pixels at its equator's density (n = W^2 / pi, W = 2 height): a
near-uniform sampling, so the poles are not over-sampled as equirectangular pixels
are. Each Gaussian

- sits at the background depth t along its ray (world frame, camera at the origin);
- is a flat disc in the surface's plane (normal from the layout plane it lies on, or
  from the depth map's local plane when following a depth map), thickness
  THICKNESS x its width;
- is sized from the depth and the angular spacing a = sqrt(4 pi / n): standard
  deviation FOOTPRINT x t a across the ray and FOOTPRINT x t a / cos(incidence) along
  the surface's slope away from the camera (clamped at MIN_COS), so neighbours tile
  without holes seen from the centre and from nearby viewpoints;
- takes its colour from the panorama, box-filtered to the sampling's resolution (SH
  degree 0), and a high opacity.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from pipeline.background.surfaces import ray_lengths, surface_normals
from pipeline.errors import Pano3DError
from pipeline.geometry.equirect import direction_to_pixel
from pipeline.geometry.gaussians import Gaussians, rgb_to_sh_dc
from pipeline.geometry.transforms import matrix_to_quat
from pipeline.scene import Layout

FOOTPRINT = 0.6
THICKNESS = 0.05
OPACITY = 0.98
MIN_COS = 0.15


def fibonacci_directions(n: int) -> np.ndarray:
    """(n, 3) unit directions of a Fibonacci sphere (equal-area, near-uniform spacing)."""
    if n < 1:
        raise Pano3DError(f"need at least one Gaussian direction, got {n}")
    i = np.arange(n, dtype=np.float64) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.maximum(1.0 - z * z, 0.0))
    phi = math.pi * (1.0 + math.sqrt(5.0)) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def count_for_height(height: int) -> int:
    """Directions matching the equator's pixel density of an (height, 2 height) panorama."""
    return int(round((2 * height) ** 2 / math.pi))


def sample_panorama(image: np.ndarray, directions: np.ndarray, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
    """(H, 2H, C) or (H, 2H) image sampled along (n, 3) directions -> (n, C) or (n,)
    float32; columns wrap across the seam, rows clamp at the poles."""
    H = image.shape[0]
    u, v = direction_to_pixel(directions, H)
    pad = 2
    img = image.astype(np.float32)
    padded = np.concatenate([img[:, -pad:], img, img[:, :pad]], axis=1)
    # remap wants maps below 32767 on a side: lay the samples out in rows of 1024.
    n = len(directions)
    rows = -(-n // 1024)
    mx = np.zeros(rows * 1024, np.float32)
    my = np.zeros(rows * 1024, np.float32)
    mx[:n] = u - 0.5 + pad
    my[:n] = v - 0.5
    out = cv2.remap(
        padded, mx.reshape(rows, 1024), my.reshape(rows, 1024), interpolation, borderMode=cv2.BORDER_REPLICATE
    )
    return out.reshape((rows * 1024,) + image.shape[2:])[:n]


def depth_normals(depth: np.ndarray) -> np.ndarray:
    """(H, 2H, 3) unit world normals of a ray-length depth map's surface, facing the
    camera, from the cross product of its horizontal and vertical neighbour differences
    (columns wrap); zero where the depth is unknown."""
    from pipeline.geometry.depth import backproject_equirect

    pts = backproject_equirect(depth)
    du = np.roll(pts, -1, axis=1) - np.roll(pts, 1, axis=1)
    dv = np.concatenate([pts[1:2] - pts[0:1], pts[2:] - pts[:-2], pts[-1:] - pts[-2:-1]], axis=0)
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    n = np.where(norm > 1e-12, n / np.where(norm > 1e-12, norm, 1.0), 0.0)
    facing = np.einsum("hwc,hwc->hw", n, pts) > 0
    n[facing] *= -1.0
    return np.nan_to_num(n)


def disc_frames(directions: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(n, 3, 3) rotations with columns (slope, across, normal): `slope` the ray's
    direction projected into the surface plane, `across` perpendicular to it in the
    plane (any frame where the ray meets the plane head on)."""
    n = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    slope = directions - np.einsum("ij,ij->i", directions, n)[:, None] * n
    length = np.linalg.norm(slope, axis=1, keepdims=True)
    helper = np.where(np.abs(n[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    fallback = np.cross(helper, n)
    slope = np.where(
        length > 1e-6, slope / np.maximum(length, 1e-12), fallback / np.linalg.norm(fallback, axis=1, keepdims=True)
    )
    across = np.cross(n, slope)
    return np.stack([slope, across, n], axis=2)


def background_gaussians(
    rgb: np.ndarray,
    layout: Layout,
    *,
    height: int = 512,
    depth: np.ndarray | None = None,
    hole: np.ndarray | None = None,
) -> Gaussians:
    """World-frame background Gaussians (module docstring) from the (H, 2H, 3) uint8
    inpainted panorama and the layout; with `depth` ((H', 2H') ray length, metres, NaN
    unknown) the Gaussians follow it instead, except inside `hole` ((H', 2H') bool: the
    objects, whose depth is not the background's) and where it is unknown."""
    n = count_for_height(height)
    dirs = fibonacci_directions(n)
    t, surface = ray_lengths(layout, dirs)
    normals = surface_normals(layout, surface)
    if depth is not None:
        depth = np.asarray(depth, dtype=np.float64)
        known = np.isfinite(depth) & (depth > 0)
        if hole is not None:
            known &= ~np.asarray(hole, bool)
        follow = sample_panorama(known.astype(np.float32), dirs, cv2.INTER_NEAREST) > 0.5
        t = np.where(follow, sample_panorama(np.where(known, depth, 0.0), dirs, cv2.INTER_NEAREST), t)
        dn = sample_panorama(depth_normals(np.where(known, depth, np.nan)), dirs, cv2.INTER_NEAREST)
        ok = follow & (np.linalg.norm(dn, axis=1) > 0.5)
        normals = np.where(ok[:, None], dn, normals)
    # Colours box-filtered to the sampling's own resolution, so detail finer than the
    # spacing does not alias.
    small = cv2.resize(rgb, (2 * height, height), interpolation=cv2.INTER_AREA) if rgb.shape[0] > height else rgb
    colors = sample_panorama(small, dirs) / 255.0
    spacing = math.sqrt(4.0 * math.pi / n)
    cos_inc = np.maximum(np.abs(np.einsum("ij,ij->i", dirs, normals)), MIN_COS)
    across = FOOTPRINT * t * spacing
    scales = np.stack([across / cos_inc, across, THICKNESS * across], axis=1)
    # float32, the precision of the PLY files they go to: half the memory and the
    # checkpoint of the largest array set of a job.
    return Gaussians(
        means=(dirs * t[:, None]).astype(np.float32),
        log_scales=np.log(scales).astype(np.float32),
        quats=matrix_to_quat(disc_frames(dirs, normals)).astype(np.float32),
        opacity_logits=np.full(n, math.log(OPACITY / (1.0 - OPACITY)), np.float32),
        sh_dc=rgb_to_sh_dc(np.clip(colors, 0.0, 1.0).astype(np.float64)).astype(np.float32),
        sh_rest=np.zeros((n, 0, 3), np.float32),
    )
