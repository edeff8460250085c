"""Samples of a triangle mesh's surface, uniform by area: the one surface sampler.

Two ways of drawing, both deterministic per seed and both uniform over the surface:

- independent (`stratified=False`): every sample picks its face with probability
  proportional to its area and a uniform point in it, independently of the others. The
  benchmark metrics' point sets (conventions section 8) are drawn so.
- stratified (`stratified=True`): faces are chosen by systematic sampling of the
  cumulative area (one random offset, evenly spaced), so every face gets its area's
  share of samples to within one; inside a face the j-th sample follows a 2D Kronecker
  (R2) low-discrepancy sequence with a random per-face shift, folded into the triangle.
  Far more even than independent draws, which is what the splatting renderers need
  (less coverage noise per sample; `pipeline.render.surface` adds colours and normals).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from pipeline.errors import Pano3DError

# Steps of the R2 sequence: 1 / g and 1 / g^2, g the plastic number.
_R2 = (0.7548776662466927, 0.5698402909980532)


class TriangleMesh(Protocol):
    """Anything with vertices (V, 3) and faces (F, 3) vertex indices: a trimesh.Trimesh,
    a `pipeline.render.meshscene.MeshScene`."""

    @property
    def vertices(self) -> np.ndarray: ...

    @property
    def faces(self) -> np.ndarray: ...


@dataclass(frozen=True)
class SurfaceSample:
    """n samples in the mesh's frame: points (n, 3) float64, the face (n,) each lies on,
    its barycentric weights (n, 3) of that face's corners, and the area (float) of the
    surface patch each sample stands for (total area / n)."""

    points: np.ndarray
    face: np.ndarray
    bary: np.ndarray
    area: float


def sample_surface(mesh: TriangleMesh, n: int, *, seed: int = 0, stratified: bool = False) -> SurfaceSample:
    """`n` samples uniform by area on the mesh surface (module docstring for the two
    ways); the same seed gives the same samples."""
    if n < 1:
        raise Pano3DError(f"need at least one surface sample, got n={n}")
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces)
    triangles = vertices[faces]
    if len(triangles) == 0:
        raise Pano3DError("cannot sample a mesh without faces")
    areas = 0.5 * np.linalg.norm(np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]), axis=1)
    total = float(areas.sum())
    if not np.isfinite(total) or total <= 0.0:
        raise Pano3DError("cannot sample a mesh whose surface area is zero or not finite")
    rng = np.random.default_rng(seed)
    if stratified:
        positions = (np.arange(n) + rng.random()) * (total / n)
        face = np.minimum(np.searchsorted(np.cumsum(areas), positions, side="right"), len(areas) - 1)
        first = np.flatnonzero(np.r_[True, face[1:] != face[:-1]])
        j = np.arange(n) - np.repeat(first, np.diff(np.r_[first, n]))
        shift = rng.random((len(areas), 2))[face]
        u = (shift[:, 0] + j * _R2[0]) % 1.0
        v = (shift[:, 1] + j * _R2[1]) % 1.0
    else:
        face = np.minimum(np.searchsorted(np.cumsum(areas) / total, rng.random(n), side="right"), len(areas) - 1)
        u, v = rng.random(n), rng.random(n)
    # Folding (u, v) back into the triangle keeps the density uniform.
    fold = u + v > 1.0
    u[fold], v[fold] = 1.0 - u[fold], 1.0 - v[fold]
    bary = np.stack([1.0 - u - v, u, v], axis=1)
    if stratified:
        points = np.einsum("nk,nkc->nc", bary, triangles[face])
    else:
        # The same point as the weighted sum, rounded differently: this form is kept so
        # that the metrics' point sets (and every published figure) stay bit for bit.
        a, b, c = triangles[face, 0], triangles[face, 1], triangles[face, 2]
        points = a + u[:, None] * (b - a) + v[:, None] * (c - a)
    return SurfaceSample(points, face, bary, total / n)
