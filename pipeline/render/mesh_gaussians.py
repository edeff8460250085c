"""3D Gaussians covering a mesh surface: one flat Gaussian per surface sample, lying in
the face plane, coloured with the surface albedo (SH degree 0).

Used to test the Gaussian rasterizer against the mesh ray caster (the same surface
rendered both ways) and to turn meshes into splats for previews. Each sample stands
for an area a of surface (spacing sqrt(a)); its Gaussian has in-plane standard
deviation `footprint * sqrt(a)` and `thickness` times that along the normal, so
neighbours overlap enough to make the surface opaque without visibly blurring it.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from pipeline.geometry.gaussians import Gaussians, rgb_to_sh_dc
from pipeline.geometry.transforms import matrix_to_quat
from pipeline.render.meshscene import Geometry, Instance, MeshScene
from pipeline.render.surface import surface_points

FOOTPRINT = 0.7
THICKNESS = 0.05
OPACITY = 0.98


def _tangent_frames(normals: np.ndarray) -> np.ndarray:
    """(N, 3) unit normals -> (N, 3, 3) rotations whose third column is the normal."""
    helper = np.where(np.abs(normals[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    t1 = np.cross(helper, normals)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(normals, t1)
    return np.stack([t1, t2, normals], axis=2)


def surface_gaussians(
    source: MeshScene | Geometry | Sequence[Instance],
    count: int,
    *,
    seed: int = 0,
    footprint: float = FOOTPRINT,
    thickness: float = THICKNESS,
    opacity: float = OPACITY,
) -> Gaussians:
    """`count` flat Gaussians on the surface of a mesh, scene or instances (its frame)."""
    if not 0.0 < opacity < 1.0:
        raise ValueError(f"opacity must be in (0, 1), got {opacity}")
    s = surface_points(source, count, seed=seed)
    normals = s.normals.copy()
    degenerate = np.linalg.norm(normals, axis=1) < 0.5
    normals[degenerate] = [0.0, 0.0, 1.0]
    sigma = footprint * np.sqrt(s.area)
    log_scales = np.log(np.array([sigma, sigma, max(thickness * sigma, 1e-9)]))
    return Gaussians(
        means=s.points,
        log_scales=np.broadcast_to(log_scales, (count, 3)).copy(),
        quats=matrix_to_quat(_tangent_frames(normals)),
        opacity_logits=np.full(count, np.log(opacity / (1.0 - opacity))),
        sh_dc=rgb_to_sh_dc(s.colors.astype(np.float64)),
        sh_rest=np.zeros((count, 0, 3)),
    )
