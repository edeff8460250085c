"""All instances of a render flattened into one world-frame triangle soup with
per-face lookups (instance id, normal, colour sources), built once per render call so
the ray caster needs a single BVH and colour evaluation is pure array indexing.

An *instance* is a tuple (geometry, transform, instance_id): a trimesh mesh or scene,
a 4x4 local-to-world transform (affine, e.g. conventions section 4's T) and an int id
>= 0. Scene graphs are flattened with their node transforms; point clouds and paths in
a scene are skipped (they have no surface).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import trimesh

from pipeline.render.materials import MeshColors, mesh_colors, sample_texture, texture_array

Geometry = trimesh.Trimesh | trimesh.Scene
Instance = tuple[Geometry, np.ndarray, int]


@dataclass(frozen=True)
class MeshScene:
    """F triangles in the world frame.

    vertices (V, 3) float64 world; faces (F, 3) int32; face_normals (F, 3) float64 unit
    (from the winding; zero for degenerate faces); face_instance (F,) int32;
    face_color (F, 4) float32; corner_color (F, 3, 4) float32 or None when no instance
    has vertex colours; corner_uv (F, 3, 2) float32 and face_texture (F,) int32 (-1: no
    texture) or None when no instance is textured; textures: the (h, w, 4) uint8
    images face_texture indexes.
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_normals: np.ndarray
    face_instance: np.ndarray
    face_color: np.ndarray
    corner_color: np.ndarray | None
    corner_uv: np.ndarray | None
    face_texture: np.ndarray | None
    textures: tuple[np.ndarray, ...]

    @property
    def face_count(self) -> int:
        return int(self.faces.shape[0])

    def face_areas(self) -> np.ndarray:
        """(F,) world-frame triangle areas."""
        tri = self.vertices[self.faces]
        return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)

    def albedo(self, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """(N,) face indices, (N, 3) barycentric weights of the face's corners -> (N, 3)
        float32 base colour (factor x vertex colour x bilinear texture at the UV)."""
        color = self.face_color[face].copy()
        if self.corner_color is not None:
            color *= np.einsum("nk,nkc->nc", bary, self.corner_color[face])
        if self.face_texture is not None and self.corner_uv is not None:  # set together
            tex_id = self.face_texture[face]
            for k in np.unique(tex_id[tex_id >= 0]):
                sel = np.flatnonzero(tex_id == k)
                uv = np.einsum("nk,nkc->nc", bary[sel], self.corner_uv[face[sel]])
                color[sel] *= sample_texture(self.textures[k], uv)
        return np.clip(color[:, :3], 0.0, 1.0)


def _flatten(geometry: Geometry, transform: np.ndarray) -> list[tuple[trimesh.Trimesh, np.ndarray]]:
    if isinstance(geometry, trimesh.Trimesh):
        return [(geometry, transform)]
    if isinstance(geometry, trimesh.Scene):
        parts = []
        for node in geometry.graph.nodes_geometry:
            node_transform, name = geometry.graph[node]
            mesh = geometry.geometry[name]
            if isinstance(mesh, trimesh.Trimesh) and len(mesh.faces):
                parts.append((mesh, transform @ node_transform))
        return parts
    raise TypeError(f"cannot render a {type(geometry).__name__}; pass a trimesh.Trimesh or trimesh.Scene")


def _check_instance(item) -> Instance:
    try:
        geometry, transform, instance_id = item
    except (TypeError, ValueError):
        raise TypeError("each instance must be a (mesh or scene, 4x4 transform, instance id) tuple") from None
    transform = np.asarray(transform, dtype=np.float64)
    if transform.shape != (4, 4) or not np.all(np.isfinite(transform)):
        raise ValueError(f"instance {instance_id}: transform must be a finite 4x4 matrix, got shape {transform.shape}")
    if int(instance_id) < 0:
        raise ValueError(f"instance ids must be >= 0 (-1 means 'no instance'), got {instance_id}")
    return geometry, transform, int(instance_id)


def as_instances(source: Geometry | Sequence[Instance]) -> list[Instance]:
    """A bare mesh or scene becomes instance 0 at the identity; a sequence is checked."""
    if isinstance(source, (trimesh.Trimesh, trimesh.Scene)):
        return [(source, np.eye(4), 0)]
    return [_check_instance(item) for item in source]


def build_mesh_scene(source: Geometry | Sequence[Instance]) -> MeshScene:
    """Flatten a mesh, a scene or a sequence of (geometry, 4x4 transform, id) instances."""
    parts: list[tuple[trimesh.Trimesh, np.ndarray, int]] = []
    for geometry, transform, instance_id in as_instances(source):
        parts += [(mesh, T, instance_id) for mesh, T in _flatten(geometry, transform)]

    vertex_parts: list[np.ndarray] = []
    face_parts: list[np.ndarray] = []
    instance_ids, colors = [], []
    offset = 0
    for mesh, T, instance_id in parts:
        v = np.asarray(mesh.vertices, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]
        vertex_parts.append(v)
        face_parts.append(np.asarray(mesh.faces, dtype=np.int64) + offset)
        instance_ids.append(np.full(len(mesh.faces), instance_id, np.int32))
        colors.append(mesh_colors(mesh))
        offset += len(v)
    if not parts:
        empty = np.zeros((0, 3))
        return MeshScene(
            empty,
            np.zeros((0, 3), np.int32),
            empty,
            np.zeros(0, np.int32),
            np.zeros((0, 4), np.float32),
            None,
            None,
            None,
            (),
        )
    vertices = np.concatenate(vertex_parts)
    faces = np.concatenate(face_parts).astype(np.int32)
    tri = vertices[faces]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)
    return MeshScene(
        vertices,
        faces,
        normals,
        np.concatenate(instance_ids),
        np.concatenate([c.face_color for c in colors]).astype(np.float32),
        *_corner_arrays(colors),
    )


def _corner_arrays(colors: list[MeshColors]):
    """Concatenate the optional per-corner sources, filling meshes that lack them with
    neutral values (white, uv 0, texture -1), and dedupe shared texture images."""
    corner_color = None
    if any(c.corner_color is not None for c in colors):
        corner_color = np.concatenate(
            [
                c.corner_color if c.corner_color is not None else np.ones((len(c.face_color), 3, 4), np.float32)
                for c in colors
            ]
        )
    corner_uv = face_texture = None
    textures: list[np.ndarray] = []
    if any(c.texture is not None for c in colors):
        index: dict[int, int] = {}
        uvs, ids = [], []
        for c in colors:
            F = len(c.face_color)
            if c.texture is None or c.corner_uv is None:  # a texture comes with its uvs
                uvs.append(np.zeros((F, 3, 2), np.float32))
                ids.append(np.full(F, -1, np.int32))
                continue
            key = id(c.texture)
            if key not in index:
                index[key] = len(textures)
                textures.append(texture_array(c.texture))
            uvs.append(c.corner_uv)
            ids.append(np.full(F, index[key], np.int32))
        corner_uv, face_texture = np.concatenate(uvs), np.concatenate(ids)
    return corner_color, corner_uv, face_texture, tuple(textures)
