"""Read a mesh file (GLB / glTF / OBJ / PLY / STL / OFF) into one coloured trimesh.

A file is often a scene of several parts, each with its own material (the Kenney
models: one part per PBR colour). Renderers and the GLB exporter want one mesh with
one visual, so the parts are flattened with their node transforms and their visuals
merged without losing colour:

- no part has an image texture: every part's colour becomes per-vertex RGBA
  (``ColorVisuals``). Exact, since parts never share vertices; face-coloured parts
  are unmerged first so each face keeps its own colour.
- some part has an image texture: the others become 1x1 textures of their colour and
  trimesh packs all textures into one atlas (``TextureVisuals`` with a
  ``PBRMaterial.baseColorTexture``), so photo textures survive.

Colours are those of the file (glTF baseColorFactor, OBJ Kd, vertex colours) as
uint8 RGBA; a glTF material without a baseColorFactor is white, as the glTF spec says.
"""

from __future__ import annotations

from pathlib import Path
from typing import cast

import numpy as np
import trimesh
from PIL import Image
from trimesh.visual import ColorVisuals, TextureVisuals
from trimesh.visual.material import PBRMaterial

from pipeline.errors import Pano3DError

SUPPORTED_SUFFIXES: tuple[str, ...] = (".glb", ".gltf", ".obj", ".ply", ".stl", ".off")


def load_mesh_file(path: str | Path) -> trimesh.Trimesh:
    """One Trimesh with all parts of the file, in the file's own axes and units.

    Raises Pano3DError when the file is missing, has an unsupported suffix, cannot be
    parsed, or holds no triangles (e.g. a point cloud or Gaussian-splat PLY).
    """
    p = Path(path)
    if not p.is_file():
        raise Pano3DError(f"mesh file {p} does not exist")
    suffix = p.suffix.lower()
    if suffix not in SUPPORTED_SUFFIXES:
        raise Pano3DError(f"{p.name}: unsupported mesh format {suffix!r}; use one of {', '.join(SUPPORTED_SUFFIXES)}")
    try:
        # process=False: merging vertices would mix the colours of touching parts.
        scene = trimesh.load_scene(p, process=False)
    except Exception as exc:  # parsers of user files fail in many ways; all mean "broken file"
        raise Pano3DError(
            f"{p.name}: could not be read as {suffix[1:].upper()} ({type(exc).__name__}: {exc}); "
            "check that the file is complete, or re-export it (e.g. from Blender)"
        ) from exc
    parts = _flatten(scene)
    if not parts:
        raise Pano3DError(
            f"{p.name}: contains no triangles (a point cloud, a Gaussian-splat PLY or an empty scene); "
            "an asset must be a surface mesh"
        )
    return _merge(parts)


def _flatten(scene: trimesh.Scene) -> list[trimesh.Trimesh]:
    """Copies of the scene's triangle meshes with their node transforms applied."""
    parts = []
    for node in scene.graph.nodes_geometry:
        transform, name = scene.graph[node]
        geometry = scene.geometry[name]
        if isinstance(geometry, trimesh.Trimesh) and len(geometry.faces) > 0:
            part = geometry.copy()
            part.apply_transform(transform)
            parts.append(part)
    return parts


def colour_visuals(mesh: trimesh.Trimesh) -> ColorVisuals:
    """The colours of an untextured mesh: trimesh gives every Trimesh without a texture a
    ColorVisuals (its default colour when the file has none)."""
    visual = mesh.visual
    if not isinstance(visual, ColorVisuals):
        raise Pano3DError(f"the mesh has {type(visual).__name__} where colours were expected")
    return visual


def _texture_image(mesh: trimesh.Trimesh) -> Image.Image | None:
    visual = mesh.visual
    if not isinstance(visual, TextureVisuals) or visual.uv is None:
        return None
    material = visual.material
    return getattr(material, "baseColorTexture", None) or getattr(material, "image", None)


def _material_colour(material) -> np.ndarray:
    """RGBA uint8 (4,) of an untextured material."""
    if isinstance(material, PBRMaterial):
        factor = material.baseColorFactor
        return np.full(4, 255, np.uint8) if factor is None else np.asarray(factor, np.uint8)
    return np.asarray(material.main_color, np.uint8)


def _vertex_coloured(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The part with its colour as per-vertex RGBA (V, 4) uint8."""
    visual = mesh.visual
    if isinstance(visual, TextureVisuals):
        colours = np.tile(_material_colour(visual.material), (len(mesh.vertices), 1))
        return _with_colours(mesh, colours)
    visuals = colour_visuals(mesh)
    if visuals.kind == "face":
        mesh = mesh.copy()
        face_colours = colour_visuals(mesh).face_colors
        mesh.unmerge_vertices()  # one vertex per face corner, so a face's colour stays its own
        return _with_colours(mesh, np.repeat(face_colours, 3, axis=0))
    return _with_colours(mesh, np.asarray(visuals.vertex_colors, np.uint8))


def _with_colours(mesh: trimesh.Trimesh, colours: np.ndarray) -> trimesh.Trimesh:
    return trimesh.Trimesh(
        vertices=mesh.vertices,
        faces=mesh.faces,
        vertex_normals=mesh.vertex_normals,
        visual=ColorVisuals(mesh=None, vertex_colors=colours),
        process=False,
    )


def _as_texture(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The part textured: its own image, or a 1x1 image of its mean colour."""
    if _texture_image(mesh) is not None:
        return mesh
    coloured = _vertex_coloured(mesh)
    rgba = tuple(int(c) for c in colour_visuals(coloured).vertex_colors.mean(axis=0).round())
    out = coloured.copy()
    out.visual = TextureVisuals(
        uv=np.full((len(out.vertices), 2), 0.5),
        material=PBRMaterial(baseColorTexture=Image.new("RGBA", (1, 1), rgba), metallicFactor=0.0),
    )
    return out


def _merge(parts: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    if any(_texture_image(p) is not None for p in parts):
        textured = [_as_texture(p) for p in parts]
        if len(textured) == 1:
            return textured[0]
        # Trimeshes concatenate to a Trimesh; trimesh types the result as any Geometry.
        return cast(trimesh.Trimesh, trimesh.util.concatenate(textured))
    coloured = [_vertex_coloured(p) for p in parts]
    offsets = np.cumsum([0] + [len(p.vertices) for p in coloured[:-1]])
    return trimesh.Trimesh(
        vertices=np.concatenate([p.vertices for p in coloured]),
        faces=np.concatenate([p.faces + o for p, o in zip(coloured, offsets)]),
        vertex_normals=np.concatenate([p.vertex_normals for p in coloured]),
        vertex_colors=np.concatenate([colour_visuals(p).vertex_colors for p in coloured]),
        process=False,
    )
