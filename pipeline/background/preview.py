"""A novel view of the composed Gaussian scene: the check that the background holds
up away from the panorama centre (paper supplementary: depth errors show as distorted
walls and torn surfaces once the camera moves).

The camera steps STEP metres from the panorama centre towards the deepest part of
the room (the layout's farthest wall, at eye height), never more than half the way
to that wall, and looks on in that direction, slightly down, with a wide field of
view; rendered with the Gaussian rasterizer.
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.background.surfaces import wall_hits
from pipeline.errors import Pano3DError
from pipeline.geometry.camera import PinholeCamera
from pipeline.geometry.gaussians import Gaussians
from pipeline.render.splat import render_gaussians
from pipeline.scene import Layout

STEP = 1.0
FOV_DEG = 100.0
PITCH_DEG = -10.0
SIZE = (384, 256)
BACKGROUND = (0.85, 0.85, 0.85)
OBJECT_BUDGET = 40_000


def novel_camera(layout: Layout | None, size: tuple[int, int] = SIZE) -> PinholeCamera:
    """The preview camera (module docstring); without a layout it steps along +Y."""
    lon = 0.0
    step = STEP
    if layout is not None and layout.polygon is not None:
        probe = np.linspace(-math.pi, math.pi, 360, endpoint=False)
        r, _ = wall_hits(np.asarray(layout.polygon, np.float64), np.stack([np.sin(probe), np.cos(probe)], axis=1))
        r = np.where(np.isfinite(r), r, 0.0)
        k = int(np.argmax(r))
        lon = float(probe[k])
        step = min(STEP, 0.5 * float(r[k]))
    position = step * np.array([math.sin(lon), math.cos(lon), 0.0])
    return PinholeCamera.look(math.degrees(lon), PITCH_DEG, FOV_DEG, size[0], size[1], position=position)


def in_view(gaussians: Gaussians, camera: PinholeCamera) -> np.ndarray:
    """(N,) bool: Gaussians whose 3-sigma extent may reach the image (in front of the
    camera and within the frustum widened by their largest scale). The rasterizer
    would discard the others itself, but only after the work on all of them."""
    uv, z = camera.project(np.asarray(gaussians.means, dtype=np.float64))
    reach = 3.0 * np.exp(np.asarray(gaussians.log_scales, dtype=np.float64).max(axis=1))
    with np.errstate(divide="ignore", invalid="ignore"):
        margin = reach * camera.K[0, 0] / np.maximum(z, 1e-6)
    front = z + reach > 0.01
    inside = (
        (uv[:, 0] > -margin)
        & (uv[:, 0] < camera.width + margin)
        & (uv[:, 1] > -margin)
        & (uv[:, 1] < camera.height + margin)
    )
    return front & (inside | (z <= 0.01))


def thinned(gaussians: Gaussians, keep: np.ndarray, budget: int, seed: int = 0) -> Gaussians:
    """The Gaussians where `keep` (N,) bool, at most `budget` of them drawn at random
    (fixed seed), enlarged by sqrt(selected / kept) when thinned."""
    index = np.flatnonzero(keep)
    scale = 0.0
    if len(index) > budget:
        index = np.sort(np.random.default_rng(seed).choice(index, budget, replace=False))
        scale = 0.5 * math.log(keep.sum() / budget)
    pick = {
        f: np.asarray(getattr(gaussians, f))[index]
        for f in ("means", "log_scales", "quats", "opacity_logits", "sh_dc", "sh_rest")
    }
    pick["log_scales"] = pick["log_scales"] + scale
    return Gaussians(**pick)


def novel_view(
    background: Gaussians,
    objects: Gaussians | None,
    layout: Layout | None,
    size: tuple[int, int] = SIZE,
    budget: int = OBJECT_BUDGET,
    camera: PinholeCamera | None = None,
) -> np.ndarray:
    """(h, w, 3) uint8 render from `camera` (default `novel_camera`) of the world-frame
    background and object Gaussians together (the content of scene.ply; objects thinned
    to `budget`)."""
    camera = camera if camera is not None else novel_camera(layout, size)
    parts = [thinned(background, in_view(background, camera), len(background))]
    if objects is not None and len(objects):
        parts.append(thinned(objects, in_view(objects, camera), budget))
    degree = max(p.degree for p in parts)
    if any(p.degree != degree for p in parts):
        raise Pano3DError("background and object Gaussians of different SH degrees; raise them to one degree first")
    render = render_gaussians(Gaussians.concatenate(parts), camera, background=BACKGROUND)
    return np.clip(np.round(render.rgb * 255.0), 0, 255).astype(np.uint8)
