"""Object Gaussians sampled from a placed mesh (the objects' part of scene.ply).

n = min(max_n, ceil(area * per_m2)) samples, uniform by area on the placed surface
(world frame, after T, so an anisotropic scale keeps the density uniform), made into
flat discs by the renderer's `surface_gaussians` (the same surface model its tests
check against the mesh ray caster):

- mean: the surface point (exactly on the triangle; samples are area-stratified, so
  the set is more even than independent draws and leaves fewer holes);
- colour: the material's base colour there (factor x vertex colour x texture at the
  UV, the ray caster's albedo), as the SH DC term; degree 0;
- scales: two equal in-plane standard deviations `mesh_gaussians.FOOTPRINT` x the
  sample spacing sqrt(area / n), the third `mesh_gaussians.THICKNESS` x that along
  the face normal;
- rotation: a frame of the face whose third axis is the face normal;
- opacity: `mesh_gaussians.OPACITY` (high), so the surface reads as solid.
"""

from __future__ import annotations

import math

import numpy as np
import trimesh

from pipeline.errors import Pano3DError
from pipeline.geometry.gaussians import Gaussians
from pipeline.render.mesh_gaussians import surface_gaussians
from pipeline.render.meshscene import MeshScene, build_mesh_scene

#: Nearest distance `screen_density` assumes (metres): closer, an object fills the view
#: and more Gaussians would only cost file size.
MIN_DISTANCE = 0.5


def screen_density(mesh: trimesh.Trimesh, T: np.ndarray, height: int, per_pixel: float) -> float:
    """Gaussians per m^2 that put `per_pixel` of them on each pixel the placed surface
    covers, seen head-on from the panorama centre (the world origin), in a panorama
    `height` rows tall: an equirectangular panorama has height / pi pixels per radian,
    so at the distance d of the placed mesh's bounding-box centre (at least
    MIN_DISTANCE) a square metre covers (height / (pi d))^2 pixels. Detail finer than
    the input panorama cannot be recovered from it, so a far object needs no more."""
    lo, hi = np.asarray(mesh.bounds, dtype=np.float64)
    centre = np.asarray(T, dtype=np.float64)[:3] @ np.append(0.5 * (lo + hi), 1.0)
    d = max(float(np.linalg.norm(centre)), MIN_DISTANCE)
    return per_pixel * (height / (math.pi * d)) ** 2


def gaussians_from_mesh(mesh: trimesh.Trimesh, T: np.ndarray, per_m2: float, max_n: int, seed: int = 0) -> Gaussians:
    """Degree-0 Gaussians (world frame) on the local-frame `mesh` placed by (4, 4) T."""
    scene, area = _placed(mesh, T)
    return surface_gaussians(scene, _count(area, per_m2, max_n), seed=seed)


def gaussian_count(mesh: trimesh.Trimesh, T: np.ndarray, per_m2: float, max_n: int) -> int:
    """How many Gaussians `gaussians_from_mesh` samples on `mesh` placed by T."""
    return _count(_placed(mesh, T)[1], per_m2, max_n)


def _count(area: float, per_m2: float, max_n: int) -> int:
    if per_m2 <= 0 or max_n < 1:
        raise Pano3DError(f"Gaussian density must be > 0 per m^2 and the cap >= 1, got {per_m2} and {max_n}")
    return int(min(max_n, math.ceil(area * per_m2)))


def _placed(mesh: trimesh.Trimesh, T: np.ndarray) -> tuple[MeshScene, float]:
    """The placed mesh and its world-frame surface area (m^2)."""
    scene = build_mesh_scene([(mesh, T, 0)])
    area = float(scene.face_areas().sum()) if scene.face_count else 0.0
    if not math.isfinite(area) or area <= 0.0:
        raise Pano3DError("cannot sample Gaussians on a mesh without surface area (no faces, or all degenerate)")
    return scene, area


def raise_degree(g: Gaussians, degree: int) -> Gaussians:
    """The same Gaussians with SH of a higher `degree` (zero coefficients added), so
    object and background Gaussians of different degrees can share one PLY."""
    k = (degree + 1) ** 2 - 1
    if k < g.sh_rest.shape[1]:
        raise ValueError(f"cannot lower the SH degree from {g.degree} to {degree} without losing colour")
    rest = np.concatenate([g.sh_rest, np.zeros((len(g), k - g.sh_rest.shape[1], 3))], axis=1)
    return Gaussians(g.means, g.log_scales, g.quats, g.opacity_logits, g.sh_dc, rest)


def empty_gaussians(degree: int = 0) -> Gaussians:
    """No Gaussians, with the array shapes of `degree`."""
    return Gaussians(
        np.zeros((0, 3)),
        np.zeros((0, 3)),
        np.zeros((0, 4)),
        np.zeros(0),
        np.zeros((0, 3)),
        np.zeros((0, (degree + 1) ** 2 - 1, 3)),
    )
