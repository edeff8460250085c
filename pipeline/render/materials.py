"""Material colours as trimesh loads them from GLB/OBJ: per-face base colour, per-corner
vertex colours and UVs, and bilinear sampling of base-colour textures.

glTF semantics: base colour = baseColorFactor x baseColorTexture(uv) x COLOR_0; a
missing factor is white. Simple (OBJ/MTL) materials: the image if there is one, else
Kd. trimesh stores UVs with v flipped to a lower-left origin, so texel row =
(1 - v) * height. Textures repeat (the glTF default sampler wrap mode).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from trimesh.visual.color import ColorVisuals
from trimesh.visual.material import PBRMaterial, SimpleMaterial
from trimesh.visual.texture import TextureVisuals

from pipeline.assets.mesh_file import colour_visuals


def unit_rgba(color) -> np.ndarray:
    """Colours (..., 3 or 4) -> (..., 4) float32 RGBA in [0, 1] (alpha 1 where missing).

    uint16 is read as 0..65535 (glTF normalised shorts), other integers as 0..255,
    floats as already in [0, 1].
    """
    c = np.asarray(color)
    if np.issubdtype(c.dtype, np.integer):
        c = c.astype(np.float32) / np.float32(65535.0 if c.dtype == np.uint16 else 255.0)
    else:
        c = c.astype(np.float32)
    if c.shape[-1] == 3:
        c = np.concatenate([c, np.ones(c.shape[:-1] + (1,), np.float32)], axis=-1)
    if c.shape[-1] != 4:
        raise ValueError(f"colours must have 3 or 4 channels, got shape {c.shape}")
    return c


@dataclass(frozen=True)
class MeshColors:
    """Colour sources of one mesh with F faces (any of the optional parts may be None).

    face_color (F, 4) float32: base-colour factor or face colour.
    corner_color (F, 3, 4) float32: vertex colours at each face corner.
    corner_uv (F, 3, 2) float32: texture coordinates at each face corner.
    texture: the base-colour texture image as trimesh holds it (a PIL image), kept
    unconverted so meshes sharing one material share one image.
    """

    face_color: np.ndarray
    corner_color: np.ndarray | None = None
    corner_uv: np.ndarray | None = None
    texture: object | None = None


def mesh_colors(mesh: trimesh.Trimesh) -> MeshColors:
    """Read the colour sources of a trimesh mesh (texture, factor, vertex or face colours)."""
    faces = np.asarray(mesh.faces)
    F = len(faces)
    visual = mesh.visual
    if isinstance(visual, TextureVisuals):
        material = visual.material if visual.material is not None else PBRMaterial()
        if isinstance(material, SimpleMaterial):
            # An image texture is the base colour on its own (as Blender imports OBJ
            # map_Kd); multiplying by Kd would darken textures from MTL files without
            # a Kd, which trimesh fills with grey 0.4.
            material = PBRMaterial(
                baseColorTexture=material.image,
                baseColorFactor=None if material.image is not None else material.diffuse,
            )
        if not isinstance(material, PBRMaterial):
            raise ValueError(f"unsupported material type {type(material).__name__}; expected a PBR or simple material")
        factor = np.ones(4, np.float32) if material.baseColorFactor is None else unit_rgba(material.baseColorFactor)
        corner_color = None
        vertex_color = visual.vertex_attributes.get("color") if visual.vertex_attributes else None
        if vertex_color is not None:
            corner_color = unit_rgba(vertex_color)[faces]
        texture = uv = None
        if material.baseColorTexture is not None and visual.uv is not None:
            if len(visual.uv) != len(mesh.vertices):
                raise ValueError(f"mesh has {len(mesh.vertices)} vertices but {len(visual.uv)} UVs")
            texture = material.baseColorTexture
            uv = np.asarray(visual.uv, dtype=np.float32)[faces]
        return MeshColors(np.broadcast_to(factor, (F, 4)), corner_color, uv, texture)
    if isinstance(visual, ColorVisuals) and visual.kind == "vertex":
        return MeshColors(np.ones((F, 4), np.float32), unit_rgba(visual.vertex_colors)[faces])
    # Face colours, or trimesh's default colour for a mesh without any.
    return MeshColors(unit_rgba(colour_visuals(mesh).face_colors))


def texture_array(image) -> np.ndarray:
    """A PIL image (any mode) or an (h, w, 3|4) uint8 array -> (h, w, 4) uint8 RGBA."""
    if isinstance(image, np.ndarray):
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] not in (3, 4):
            raise ValueError(f"texture arrays must be (h, w, 3|4) uint8, got {image.dtype} {image.shape}")
        if image.shape[2] == 3:
            image = np.concatenate([image, np.full(image.shape[:2] + (1,), 255, np.uint8)], axis=2)
        return np.ascontiguousarray(image)
    return np.asarray(image.convert("RGBA"))


def sample_texture(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear sample of a (h, w, C) texture at (N, 2) trimesh UVs (lower-left origin,
    repeating) -> (N, C) float32 in [0, 1] for uint8 textures.

    Texel (i, j) has its centre at uv = ((i + 0.5) / w, 1 - (j + 0.5) / h).
    """
    h, w = texture.shape[:2]
    x = uv[:, 0].astype(np.float64) * w - 0.5
    y = (1.0 - uv[:, 1].astype(np.float64)) * h - 0.5
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = (x - x0).astype(np.float32)[:, None]
    fy = (y - y0).astype(np.float32)[:, None]
    i0 = x0.astype(np.int64) % w
    j0 = y0.astype(np.int64) % h
    i1 = (i0 + 1) % w
    j1 = (j0 + 1) % h
    scale = np.float32(1.0 / 255.0) if texture.dtype == np.uint8 else np.float32(1.0)
    top = texture[j0, i0] * (1 - fx) + texture[j0, i1] * fx
    bottom = texture[j1, i0] * (1 - fx) + texture[j1, i1] * fx
    return ((top * (1 - fy) + bottom * fy) * scale).astype(np.float32)
