"""Area-uniform, evenly spread samples of a mesh surface with colours and normals.

Faces are chosen by systematic sampling of the cumulative area (one random offset,
evenly spaced), so every face gets its area's share of samples to within one; inside a
face the j-th sample follows a 2D Kronecker (R2) low-discrepancy sequence with a
random per-face shift, folded into the triangle. Every point is still uniformly
distributed over the surface, but the set is far more even than independent draws,
which is what splatting renderers need (less coverage noise per sample).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.render.meshscene import Geometry, Instance, MeshScene, build_mesh_scene

# Steps of the R2 sequence: 1 / g and 1 / g^2, g the plastic number.
_R2 = (0.7548776662466927, 0.5698402909980532)


@dataclass(frozen=True)
class SurfacePoints:
    """N samples in the mesh's frame: points (N, 3) float64, face normals (N, 3)
    (unit, from the winding), albedo (N, 3) float32 in [0, 1], area (float) of the
    surface patch each sample stands for (total area / N)."""

    points: np.ndarray
    normals: np.ndarray
    colors: np.ndarray
    area: float


def sample_surface_points(
    source: MeshScene | Geometry | Sequence[Instance], count: int, *, seed: int = 0
) -> SurfacePoints:
    """`count` samples of the surface of a mesh, scene or instances (deterministic per seed)."""
    scene = source if isinstance(source, MeshScene) else build_mesh_scene(source)
    if count < 1:
        raise ValueError(f"need at least one surface sample, got count={count}")
    areas = scene.face_areas()
    total = float(areas.sum())
    if scene.face_count == 0 or not total > 0:
        raise ValueError("cannot sample the surface of a mesh without faces of non-zero area")
    rng = np.random.default_rng(seed)
    positions = (np.arange(count) + rng.random()) * (total / count)
    face = np.minimum(np.searchsorted(np.cumsum(areas), positions, side="right"), scene.face_count - 1)
    first = np.flatnonzero(np.r_[True, face[1:] != face[:-1]])
    j = np.arange(count) - np.repeat(first, np.diff(np.r_[first, count]))
    shift = rng.random((scene.face_count, 2))[face]
    a = (shift[:, 0] + j * _R2[0]) % 1.0
    b = (shift[:, 1] + j * _R2[1]) % 1.0
    fold = a + b > 1.0
    a[fold], b[fold] = 1.0 - a[fold], 1.0 - b[fold]
    bary = np.stack([1.0 - a - b, a, b], axis=1)
    points = np.einsum("nk,nkc->nc", bary, scene.vertices[scene.faces[face]])
    colors = scene.albedo(face, bary.astype(np.float32))
    return SurfacePoints(points, scene.face_normals[face], colors, total / count)
