"""Mesh ray caster on Intel Embree (embreex, the engine behind trimesh's fast ray
queries): pinhole and equirectangular cameras, RGB / albedo / depth / instance id /
normal / alpha, optional supersampling.

One BVH per `RayCaster` (all instances concatenated, see `meshscene`); every camera's
rays go to Embree in a few large batches. We call embreex directly rather than through
`trimesh.ray.ray_pyembree.RayMeshIntersector.intersects_id`: Embree returns the hit
distance and barycentrics itself, and the trimesh wrapper's float64 re-intersection
made a 512 x 1024 panorama 4x slower (0.2 s vs 0.05 s for the rays alone) while we
would still have to recompute barycentrics for the UVs. Vertices are stored relative
to the scene's bounding-box centre so float32 keeps sub-micrometre precision for
room-sized scenes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

from pipeline.geometry.camera import PinholeCamera
from pipeline.render.lighting import HEADLIGHT, Light, shade
from pipeline.render.meshscene import Geometry, Instance, MeshScene, build_mesh_scene
from pipeline.render.rays import CENTRE, ray_directions, subpixel_offsets
from pipeline.render.result import Camera, RenderResult

# Rays per Embree call: bounds the temporary float32 copies (~100 MB per 2^22 rays).
_BATCH = 1 << 21


@dataclass(frozen=True)
class Hits:
    """First hits of N rays: face (N,) int64, -1 for a miss; t (N,) float64 distance
    along the unit ray, inf for a miss; bary (N, 3) float32 corner weights."""

    face: np.ndarray
    t: np.ndarray
    bary: np.ndarray


class RayCaster:
    """A BVH over a `MeshScene`; reuse one to render the same scene from many cameras."""

    def __init__(self, scene: MeshScene | Geometry | Sequence[Instance]):
        self.scene = scene if isinstance(scene, MeshScene) else build_mesh_scene(scene)
        self._embree = None
        self._origin = np.zeros(3)
        if self.scene.face_count:
            v = self.scene.vertices
            self._origin = 0.5 * (v.min(axis=0) + v.max(axis=0))
            self._embree = rtcore_scene.EmbreeScene()
            TriangleMesh(scene=self._embree, vertices=(v - self._origin).astype(np.float32), indices=self.scene.faces)

    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> Hits:
        """(N, 3) world origins and unit directions -> first hits."""
        n = len(directions)
        face = np.full(n, -1, np.int64)
        t = np.full(n, np.inf)
        bary = np.zeros((n, 3), np.float32)
        if self._embree is None:
            return Hits(face, t, bary)
        for start in range(0, n, _BATCH):
            sl = slice(start, min(n, start + _BATCH))
            o = np.ascontiguousarray(origins[sl] - self._origin, dtype=np.float32)
            d = np.ascontiguousarray(directions[sl], dtype=np.float32)
            out = self._embree.run(o, d, output=1)
            prim = out["primID"]
            hit = prim >= 0
            face[sl][hit] = prim[hit]
            t[sl][hit] = out["tfar"][hit]
            u, v = out["u"][hit], out["v"][hit]
            bary[sl][hit] = np.stack([1.0 - u - v, u, v], axis=1)
        return Hits(face, t, bary)

    def render(
        self, camera: Camera, *, light: Light = HEADLIGHT, supersample: int = 1, background=(0.0, 0.0, 0.0)
    ) -> RenderResult:
        """Render one camera; see `render_views`."""
        return self.render_views([camera], light=light, supersample=supersample, background=background)[0]

    def render_views(
        self, cameras: Sequence[Camera], *, light: Light = HEADLIGHT, supersample: int = 1, background=(0.0, 0.0, 0.0)
    ) -> list[RenderResult]:
        """Render several cameras with one batch of rays per sampling pass.

        supersample: s > 1 averages rgb, albedo and alpha over an s x s grid of sub-pixel
        rays (anti-aliasing, fractional coverage); depth, instance and normal still
        come from the pixel-centre ray. background: (3,) colour where nothing is hit.
        """
        background = np.asarray(background, dtype=np.float32).reshape(3)
        offsets = subpixel_offsets(supersample)
        centre = self._trace(cameras, CENTRE)
        sub = self._trace(cameras, offsets) if supersample > 1 else None
        results = []
        for k, camera in enumerate(cameras):
            H, W = camera.height, camera.width
            d, hits = centre[k]
            surface = self._surface(d, hits, light)
            instance = np.full(H * W, -1, np.int32)
            instance[surface.hit] = self.scene.face_instance[surface.face]
            depth = hits.t * (d @ camera.c2w[:3, 2]) if isinstance(camera, PinholeCamera) else hits.t
            normal = np.zeros((H * W, 3), np.float32)
            normal[surface.hit] = surface.normal
            if sub is None:
                rgb, albedo, alpha = surface.composite(background)
            else:
                S = supersample * supersample
                rgb, albedo, alpha = (
                    a.reshape((S, H * W) + a.shape[1:]).mean(axis=0)
                    for a in self._surface(*sub[k], light).composite(background)
                )
            results.append(
                RenderResult(
                    rgb=rgb.reshape(H, W, 3),
                    albedo=albedo.reshape(H, W, 3),
                    depth=depth.reshape(H, W).astype(np.float32),
                    instance=instance.reshape(H, W),
                    normal=normal.reshape(H, W, 3),
                    alpha=alpha.reshape(H, W),
                    camera=camera,
                )
            )
        return results

    def _trace(self, cameras: Sequence[Camera], offsets: np.ndarray) -> list[tuple[np.ndarray, Hits]]:
        """Per camera: (S*H*W, 3) float32 ray directions and their hits, traced in one batch."""
        dirs = [ray_directions(c, offsets).reshape(-1, 3).astype(np.float32) for c in cameras]
        origins = np.concatenate([np.broadcast_to(c.center, d.shape) for c, d in zip(cameras, dirs)])
        hits = self.intersect(origins, np.concatenate(dirs))
        out, start = [], 0
        for d in dirs:
            sl = slice(start, start + len(d))
            out.append((d, Hits(hits.face[sl], hits.t[sl], hits.bary[sl])))
            start += len(d)
        return out

    def _surface(self, d: np.ndarray, hits: Hits, light: Light) -> _Surface:
        hit = hits.face >= 0
        face = hits.face[hit]
        d_hit = d[hit]
        n = self.scene.face_normals[face].astype(np.float32)
        n[np.einsum("ij,ij->i", n, d_hit) > 0] *= -1.0
        albedo = self.scene.albedo(face, hits.bary[hit])
        return _Surface(hit, face, n, albedo, shade(albedo, n, d_hit, light))


@dataclass(frozen=True)
class _Surface:
    """What N rays see: hit (N,) bool, and for the M hits: face (M,), normal (M, 3)
    facing the camera, albedo and shaded rgb (M, 3)."""

    hit: np.ndarray
    face: np.ndarray
    normal: np.ndarray
    albedo: np.ndarray
    rgb: np.ndarray

    def composite(self, background: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(N, 3) rgb, (N, 3) albedo over the background, (N,) float32 alpha."""
        n = len(self.hit)
        rgb = np.empty((n, 3), np.float32)
        albedo = np.empty((n, 3), np.float32)
        rgb[:] = background
        albedo[:] = background
        rgb[self.hit] = self.rgb
        albedo[self.hit] = self.albedo
        return rgb, albedo, self.hit.astype(np.float32)


def render_mesh(
    scene: MeshScene | Geometry | Sequence[Instance],
    camera: Camera,
    *,
    light: Light = HEADLIGHT,
    supersample: int = 1,
    background=(0.0, 0.0, 0.0),
) -> RenderResult:
    """Ray-cast a mesh, a scene or (geometry, 4x4 transform, instance id) instances into
    one pinhole or equirectangular camera (builds the BVH for this call)."""
    return RayCaster(scene).render(camera, light=light, supersample=supersample, background=background)


def render_mesh_views(
    scene: MeshScene | Geometry | Sequence[Instance],
    cameras: Sequence[Camera],
    *,
    light: Light = HEADLIGHT,
    supersample: int = 1,
    background=(0.0, 0.0, 0.0),
) -> list[RenderResult]:
    """Like `render_mesh` for several cameras sharing one BVH and one ray batch."""
    return RayCaster(scene).render_views(cameras, light=light, supersample=supersample, background=background)
