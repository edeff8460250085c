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

Merging (`merge_levels` k > 0, background.merge_levels): where a region is flat, one
Gaussian of a coarser Fibonacci sphere (n / 4^j directions, j = k .. 1, coarsest
first) replaces the fine ones nearest to it, built the same way at its own spacing and
colour resolution, its footprint `merged_footprint(j)`. A coarse direction merges when,
around it in the panorama, the colours vary by at most the tolerance within
COLOUR_REACH x its spacing and one layout surface covers REACH x its spacing (where the
depth map is followed nothing merges). Walls, floor and ceiling of one colour then cost
a quarter (a sixteenth, ...) of the Gaussians; edges, texture and everything the depth
map shapes stay at the full density.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from pipeline.background.surfaces import layout_depth, ray_lengths, surface_normals
from pipeline.errors import Pano3DError
from pipeline.geometry.equirect import direction_to_pixel
from pipeline.geometry.gaussians import Gaussians, rgb_to_sh_dc
from pipeline.geometry.transforms import matrix_to_quat
from pipeline.scene import Layout

FOOTPRINT = 0.6
THICKNESS = 0.05
OPACITY = 0.98
MIN_COS = 0.15
#: Merging (module docstring): how far, in coarse spacings, the surface must be one
#: (a merged disc's footprint shows to about 3 standard deviations, 2.4 spacings; a
#: floor disc reaching over a wall would be drawn in front of it) and the colours flat
#: (the cell itself, about 0.6 spacings, and a margin: colour bleeds only within a surface).
REACH = 2.5
COLOUR_REACH = 1.0
#: Fine Gaussians within this share of a coarse spacing of a merged one go with it alone.
INNER = 0.45
#: The 3DGS low-pass (px^2) that splat viewers and pipeline.render.splat add to every Gaussian.
VIEWER_BLUR = 0.3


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


def _colour_image(rgb: np.ndarray, height: int) -> np.ndarray:
    """The panorama box-filtered to a `height`-row sampling's own resolution (when it is
    larger), so detail finer than the spacing does not alias."""
    return cv2.resize(rgb, (2 * height, height), interpolation=cv2.INTER_AREA) if rgb.shape[0] > height else rgb


def _surfels(
    rgb: np.ndarray,
    layout: Layout,
    dirs: np.ndarray,
    height: int,
    depth: np.ndarray | None,
    known: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray length (n,), unit normal (n, 3) and colour (n, 3) in [0, 1] of the background
    along `dirs`, the colour from `_colour_image(rgb, height)`."""
    t, surface = ray_lengths(layout, dirs)
    normals = surface_normals(layout, surface)
    if depth is not None and known is not None:
        follow = sample_panorama(known.astype(np.float32), dirs, cv2.INTER_NEAREST) > 0.5
        t = np.where(follow, sample_panorama(np.where(known, depth, 0.0), dirs, cv2.INTER_NEAREST), t)
        dn = sample_panorama(depth_normals(np.where(known, depth, np.nan)), dirs, cv2.INTER_NEAREST)
        ok = follow & (np.linalg.norm(dn, axis=1) > 0.5)
        normals = np.where(ok[:, None], dn, normals)
    colors = np.clip(sample_panorama(_colour_image(rgb, height), dirs) / 255.0, 0.0, 1.0)
    return t, normals, colors


def _window_max(image: np.ndarray, radius: float, erode: bool = False) -> np.ndarray:
    """The largest (smallest with `erode`) value of an (H, 2H, ...) uint8 panorama within
    `radius` equator pixels of each pixel: an angle, so wider in columns towards the
    poles (columns wrap, rows clamp)."""
    H, W = image.shape[:2]
    r = max(1, math.ceil(radius))
    # Columns a window needs at each row: r / cos(latitude) at the window's edge nearest
    # the pole, rounded up to r x a power of 2, so that a few window widths serve.
    lat = np.abs(0.5 - (np.arange(H) + 0.5) / H) * math.pi + r * math.pi / H
    need = np.where(lat < math.pi / 2, r / np.maximum(np.cos(lat), 1e-9), np.inf)
    half = np.minimum(r * 2 ** np.ceil(np.log2(np.maximum(need / r, 1.0))), W // 2).astype(int)
    op = cv2.erode if erode else cv2.dilate
    out = np.empty_like(image)
    for h in np.unique(half):
        rows = np.flatnonzero(half == h)
        top, bottom = max(rows[0] - r, 0), min(rows[-1] + r + 1, H)
        strip = image[top:bottom]
        strip = np.concatenate([strip[:, W - h :], strip, strip[:, :h]], axis=1)
        kernel = np.ones((2 * r + 1, 2 * h + 1), np.uint8)
        out[rows] = op(strip, kernel, borderType=cv2.BORDER_REPLICATE)[rows - top, h : h + W]
    return out


def flat_map(rgb: np.ndarray, surface: np.ndarray, level: int, tolerance: float) -> np.ndarray:
    """(H, 2H) bool: where a Gaussian merging 4^level directions of a (H, 2H) sampling
    may replace them: within COLOUR_REACH x its spacing the (H, 2H, 3) uint8 colours
    vary by at most `tolerance` (0-1) in every channel (its colour is theirs), and within
    REACH x its spacing the (H, 2H) surface id (-1: none) is one id >= 0 (as far as its
    footprint shows from the centre: a floor disc reaching over a wall would be sorted
    in front of it)."""
    spacing = 2.0**level  # pixels
    hi = _window_max(rgb, COLOUR_REACH * spacing)
    lo = _window_max(rgb, COLOUR_REACH * spacing, erode=True)
    flat = (hi.astype(np.int16) - lo).max(axis=2) <= tolerance * 255.0
    edge = (surface < 0) | (surface != np.roll(surface, 1, axis=1))
    edge[1:] |= surface[1:] != surface[:-1]
    return flat & (_window_max(edge.astype(np.uint8), REACH * spacing) == 0)


def _gaussians(
    dirs: np.ndarray, t: np.ndarray, normals: np.ndarray, colors: np.ndarray, spacing: float, footprint: float
) -> Gaussians:
    """Discs (module docstring) along `dirs` at an angular `spacing`, `footprint` x
    spacing wide; float32, the precision of the PLY files they go to."""
    n = len(dirs)
    cos_inc = np.maximum(np.abs(np.einsum("ij,ij->i", dirs, normals)), MIN_COS)
    across = footprint * t * spacing
    scales = np.stack([across / cos_inc, across, THICKNESS * across], axis=1)
    return Gaussians(
        means=(dirs * t[:, None]).astype(np.float32),
        log_scales=np.log(scales).astype(np.float32),
        quats=matrix_to_quat(disc_frames(dirs, normals)).astype(np.float32),
        opacity_logits=np.full(n, math.log(OPACITY / (1.0 - OPACITY)), np.float32),
        sh_dc=rgb_to_sh_dc(colors.astype(np.float64)).astype(np.float32),
        sh_rest=np.zeros((n, 0, 3), np.float32),
    )


def merged_footprint(level: int) -> float:
    """Footprint (x spacing) of a Gaussian merging 4^level directions: as wide, once a
    viewer's VIEWER_BLUR px^2 low-pass is added at the panorama's own resolution (one
    pixel per fine spacing), as a fine one then is for its spacing, so merged regions
    are as opaque as the rest instead of showing what lies behind them."""
    return math.sqrt(FOOTPRINT**2 + VIEWER_BLUR * (1.0 - 4.0**-level))


def background_gaussians(
    rgb: np.ndarray,
    layout: Layout,
    *,
    height: int = 512,
    depth: np.ndarray | None = None,
    hole: np.ndarray | None = None,
    merge_levels: int = 0,
    merge_tolerance: float = 0.0,
) -> Gaussians:
    """World-frame background Gaussians (module docstring) from the (H, 2H, 3) uint8
    inpainted panorama and the layout; with `depth` ((H', 2H') ray length, metres, NaN
    unknown) the Gaussians follow it instead, except inside `hole` ((H', 2H') bool: the
    objects, whose depth is not the background's) and where it is unknown.

    merge_levels > 0: flat regions (colour range within `merge_tolerance`) get fewer,
    larger Gaussians (module docstring), after the fine ones in the result."""
    n = count_for_height(height)
    dirs = fibonacci_directions(n)
    known = None
    if depth is not None:
        depth = np.asarray(depth, dtype=np.float64)
        known = np.isfinite(depth) & (depth > 0)
        if hole is not None:
            known &= ~np.asarray(hole, bool)
    t, normals, colors = _surfels(rgb, layout, dirs, height, depth, known)
    taken = np.zeros(n, bool)
    parts = []
    if merge_levels:
        from scipy.spatial import cKDTree

        image = _colour_image(rgb, height)
        if image.shape[0] != height:  # an input smaller than the sampling: the sampling's own pixels
            image = cv2.resize(image, (2 * height, height), interpolation=cv2.INTER_LINEAR)
        surface = layout_depth(layout, image.shape[0])[1]
        if known is not None:
            # Where the depth map is followed its surface is no layout plane: kept fine.
            follow = cv2.resize(known.astype(np.uint8), surface.shape[::-1], interpolation=cv2.INTER_NEAREST)
            surface = np.where(follow > 0, -1, surface)
    for level in range(merge_levels, 0, -1):
        m = max(1, round(n / 4**level))
        cdirs = fibonacci_directions(m)
        flat = flat_map(image, surface, level, merge_tolerance)
        candidates = np.flatnonzero(sample_panorama(flat.astype(np.float32), cdirs, cv2.INTER_NEAREST) > 0.5)
        # A coarse Gaussian's cell: the fine directions nearest to it; it is written when
        # some of its cell is not taken by a coarser one yet.
        distance, near = cKDTree(cdirs).query(dirs, k=2)
        cell = near[:, 0]
        free = np.bincount(cell, weights=~taken, minlength=m) > 0
        merged = np.zeros(m, bool)
        merged[candidates] = free[candidates]
        if not merged.any():
            continue
        # A fine Gaussian goes where the coarse one covers it alone (near its centre) or
        # with the next one; at a merged region's edge the fine ones there stay, since
        # one coarse disc's edge is not opaque.
        inner = distance[:, 0] <= INNER * math.sqrt(4.0 * math.pi / m)
        taken |= merged[cell] & (inner | merged[near[:, 1]])
        coarse = _surfels(rgb, layout, cdirs[merged], max(1, round(height / 2**level)), depth, known)
        parts.append(_gaussians(cdirs[merged], *coarse, math.sqrt(4.0 * math.pi / m), merged_footprint(level)))
    keep = ~taken
    spacing = math.sqrt(4.0 * math.pi / n)
    parts.insert(0, _gaussians(dirs[keep], t[keep], normals[keep], colors[keep], spacing, FOOTPRINT))
    return parts[0] if len(parts) == 1 else Gaussians.concatenate(parts)
