"""Surface samples with colours and normals, for the splatting renderers: the
stratified draw of `pipeline.geometry.surface.sample_surface` (evenly spread, so less
coverage noise per sample), shaded from the mesh's materials."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.geometry.surface import sample_surface
from pipeline.render.meshscene import Geometry, Instance, MeshScene, build_mesh_scene


@dataclass(frozen=True)
class SurfacePoints:
    """N samples in the mesh's frame: points (N, 3) float64, face normals (N, 3)
    (unit, from the winding), albedo (N, 3) float32 in [0, 1], area (float) of the
    surface patch each sample stands for (total area / N)."""

    points: np.ndarray
    normals: np.ndarray
    colors: np.ndarray
    area: float


def surface_points(source: MeshScene | Geometry | Sequence[Instance], count: int, *, seed: int = 0) -> SurfacePoints:
    """`count` shaded samples of the surface of a mesh, scene or instances (deterministic per seed)."""
    scene = source if isinstance(source, MeshScene) else build_mesh_scene(source)
    s = sample_surface(scene, count, seed=seed, stratified=True)
    colors = scene.albedo(s.face, s.bary.astype(np.float32))
    return SurfacePoints(s.points, scene.face_normals[s.face], colors, s.area)
