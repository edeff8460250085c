"""Scene and object GLB files (conventions section 6).

One node per placed object, named after the instance. The node's mesh is the asset's
local-frame mesh turned once into glTF axes (C v, C = world_to_axes("y-up")) and its
matrix is T_gltf = C T C^-1, so the node's world-space geometry in glTF axes is
T_gltf (C v) = C (T v): the glTF view of the placed object (see `axes`). An object
therefore stays upright, centred on its own pivot, and separately editable in Blender
or three.js. Node extras carry label, instance, asset source, T in world axes
(row-major 4x4 list), the per-stage scores and, once computed, the mask IoU.

Every mesh gets an explicit non-metallic PBR material: trimesh writes vertex-coloured
meshes without a material, and glTF's default material is fully metallic, which renders
black in three.js without an environment map. Base-colour textures and vertex colours
are kept. A background (room) mesh, world frame, becomes a node named "room".
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from trimesh.exchange.gltf import export_glb
from trimesh.visual.color import ColorVisuals
from trimesh.visual.material import PBRMaterial, SimpleMaterial
from trimesh.visual.texture import TextureVisuals

from pipeline.assets.mesh_file import colour_visuals
from pipeline.errors import Pano3DError
from pipeline.export.axes import transform_to_axes, world_to_axes
from pipeline.scene import ObjectResult

ROOM_NODE = "room"
METALLIC = 0.0
ROUGHNESS = 0.9


def check_transform(T: np.ndarray | None, name: str) -> np.ndarray:
    """T as a (4, 4) float64 affine local -> world map with det > 0, or a Pano3DError
    naming the object (a GLB node matrix must be a finite, orientation-keeping TRS)."""
    if T is None:
        raise Pano3DError(f"object {name!r} is marked placed but has no transform T")
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise Pano3DError(f"object {name!r}: T must be a finite 4x4 matrix, got shape {T.shape}")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0]):
        raise Pano3DError(f"object {name!r}: T must be affine (last row 0 0 0 1), got {T[3].tolist()}")
    if np.linalg.det(T[:3, :3]) <= 0.0:
        raise Pano3DError(
            f"object {name!r}: T mirrors or flattens the object (det <= 0); "
            "an object transform is a rotation times positive scales"
        )
    return T


def _non_metallic(material: PBRMaterial | None = None) -> PBRMaterial:
    """A copy of `material` (or plain white) with metallic 0 and roughness 0.9, textures kept."""
    out = PBRMaterial(name="pano3d") if material is None else material.copy()
    out.metallicFactor = METALLIC
    out.roughnessFactor = ROUGHNESS
    return out


def gltf_mesh(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """A copy of `mesh` (any frame, Z-up) turned into glTF axes, with an explicit
    non-metallic material carrying its colours:

    texture -> the same PBR material (base-colour texture, factor, uv, vertex colours)
    vertex colours -> white material x COLOR_0
    face colours -> faces unmerged so every corner carries its face's colour as COLOR_0
    no colours -> the renderer's default colour as the base-colour factor
    """
    out = mesh.copy()
    out.metadata.clear()  # trimesh writes mesh metadata as extras; keep source paths out of the file
    visual = out.visual
    if isinstance(visual, TextureVisuals):
        material = visual.material
        if isinstance(material, SimpleMaterial):
            material = material.to_pbr()
        if not isinstance(material, PBRMaterial):
            raise Pano3DError(
                f"mesh material {type(material).__name__} cannot be exported; expected a PBR or simple material"
            )
        colors = (visual.vertex_attributes or {}).get("color")
        out.visual = TextureVisuals(uv=visual.uv, material=_non_metallic(material))
        if colors is not None:
            out.visual.vertex_attributes["color"] = np.asarray(colors)
    elif isinstance(visual, ColorVisuals) and visual.kind in ("vertex", "face"):
        if visual.kind == "face":
            out.unmerge_vertices()
        colors = np.asarray(colour_visuals(out).vertex_colors)
        out.visual = TextureVisuals(material=_non_metallic())
        out.visual.vertex_attributes["color"] = colors
    else:
        material = _non_metallic()
        material.baseColorFactor = np.asarray(colour_visuals(out).face_colors[0], dtype=np.uint8)
        out.visual = TextureVisuals(material=material)
    out.apply_transform(world_to_axes("y-up"))
    return out


def scores_of(obj: ObjectResult) -> dict[str, dict[str, float]]:
    """Per stage, the scores of its last history step (a stage may run several steps)."""
    return {step.stage: dict(step.score) for step in obj.history}


def node_extras(obj: ObjectResult, T: np.ndarray) -> dict[str, Any]:
    """The JSON extras of an object's node (three.js exposes them as userData)."""
    extras: dict[str, Any] = {
        "label": obj.label,
        "instance": obj.name,
        "asset": obj.asset.source if obj.asset is not None else None,
        "T_world": T.tolist(),
        "scores": scores_of(obj),
    }
    if obj.mask_iou is not None:
        extras["mask_iou"] = float(obj.mask_iou)
    return extras


def exportable(objects: Sequence[ObjectResult]) -> list[ObjectResult]:
    """The objects a GLB holds: placed ones with a mesh (failed objects are listed in
    transforms.json only; Gaussian-only assets are in the PLY files only)."""
    return [o for o in objects if o.status == "placed" and o.asset is not None and o.asset.mesh is not None]


def scene_for_glb(objects: Sequence[ObjectResult], room_mesh: trimesh.Trimesh | None = None) -> trimesh.Scene:
    """The trimesh scene `write_scene_glb` writes (nodes as in the module docstring)."""
    scene = trimesh.Scene()
    names: set[str] = set()
    for obj in exportable(objects):
        if obj.name in names or (obj.name == ROOM_NODE and room_mesh is not None):
            raise Pano3DError(
                f"two nodes would be named {obj.name!r}; instance names must be unique "
                f"(and not {ROOM_NODE!r} when the scene has a room mesh)"
            )
        names.add(obj.name)
        T = check_transform(obj.T, obj.name)
        scene.add_geometry(
            gltf_mesh(obj.asset_mesh()),
            node_name=obj.name,
            geom_name=obj.name,
            transform=transform_to_axes(T, "y-up"),
            metadata=node_extras(obj, T),
        )
    if room_mesh is not None:
        scene.add_geometry(
            gltf_mesh(room_mesh),
            node_name=ROOM_NODE,
            geom_name=ROOM_NODE,
            metadata={"label": ROOM_NODE, "instance": ROOM_NODE},
        )
    return scene


def write_scene_glb(
    objects: Sequence[ObjectResult], path: str | Path, room_mesh: trimesh.Trimesh | None = None
) -> Path:
    """Write the scene GLB: one node per placed object with a mesh, plus a "room" node
    for a world-frame background mesh (an empty but valid scene when there is neither).
    Returns the path."""
    scene = scene_for_glb(objects, room_mesh)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # Normals are left out: glTF viewers then shade flat, which is what the low-poly
    # assets are made for, and no zero normal of a degenerate face can break validation.
    path.write_bytes(export_glb(scene, include_normals=False))
    return path


def write_object_glb(obj: ObjectResult, path: str | Path) -> Path:
    """One placed object's GLB, with the scene GLB's node convention (mesh in the local
    frame, T_gltf as the node matrix), so it drops into place when imported."""
    if not exportable([obj]):
        raise Pano3DError(
            f"object {obj.name!r} has no GLB: it is {obj.status}"
            f"{' (' + obj.error + ')' if obj.error else ''} or its asset has no mesh"
        )
    return write_scene_glb([obj], path)
