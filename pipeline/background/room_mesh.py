"""The empty room as one textured mesh: floor, walls and ceiling of the layout with the
inpainted panorama projected onto them (the scene GLB's "room" node).

One mesh, one texture (the panorama itself), so exporters never have to merge
textured parts. The mesh is a grid over the directions seen from the camera: one
vertex column per longitude (uniform steps plus every corner's longitude, and at an
occluding corner two columns at the same longitude, the near and the far wall), each
column running from the zenith down the ceiling to the ceiling-wall boundary, down
the wall to the floor-wall boundary and over the floor to the nadir, with a fixed
number of rows in each part. Every triangle therefore lies on one plane, and each
vertex's UV is its own equirectangular coordinate (u = lon / 2 pi + 1/2, v =
1/2 + lat / pi, trimesh's lower-left origin), so the mesh seen from the panorama
centre shows the panorama exactly. The first and last columns are the seam
(lon = -pi and +pi: same positions, u = 0 and u = 1), so no triangle crosses it.
Faces are wound to face the camera (glTF renders one side only). Only what the
camera sees is built: walls hidden behind an occluding corner are not.
"""

from __future__ import annotations

import math

import numpy as np
import trimesh
from PIL import Image
from trimesh.visual import TextureVisuals
from trimesh.visual.material import PBRMaterial

from pipeline.background.surfaces import check_layout, wall_hits
from pipeline.scene import Layout

#: Uniform longitude steps around the panorama, and rows in each part of a column.
COLUMNS = 256
CEILING_ROWS = 24
WALL_ROWS = 32
FLOOR_ROWS = 24
#: Longitude offset (radians) probing either side of a corner.
_PROBE = 1e-6


def _column_longitudes(polygon: np.ndarray) -> np.ndarray:
    """Sorted longitudes in [-pi, pi]: uniform steps, both seam ends, every corner."""
    uniform = np.linspace(-math.pi, math.pi, COLUMNS + 1)
    corners = np.arctan2(polygon[:, 0], polygon[:, 1])
    return np.unique(np.concatenate([uniform, corners]))


def _columns(polygon: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Longitudes (M,) and wall distances (M,) of the vertex columns; a longitude whose
    two sides see walls at different distances (an occluding corner) appears twice,
    in longitude order: the distance just before it, then just after."""
    lon = _column_longitudes(polygon)
    sides = []
    for offset in (-_PROBE, _PROBE):
        probe = np.clip(lon + offset, -math.pi, math.pi)
        sides.append(wall_hits(polygon, np.stack([np.sin(probe), np.cos(probe)], axis=1))[0])
    before, after = sides
    out_lon: list[float] = []
    out_r: list[float] = []
    for a, rb, ra in zip(lon, before, after):
        both = [rb] if abs(rb - ra) < 1e-3 * max(rb, 1.0) else [rb, ra]
        out_lon += [a] * len(both)
        out_r += both
    return np.array(out_lon), np.array(out_r)


def room_mesh(layout: Layout, texture: np.ndarray) -> trimesh.Trimesh:
    """World-frame room mesh of `layout`, textured with the (H, 2H, 3) uint8 panorama
    (see the module docstring)."""
    polygon, floor_z, ceiling_z = check_layout(layout)
    lon, r = _columns(polygon)
    lat_c = np.arctan2(ceiling_z, r)
    lat_f = np.arctan2(floor_z, r)
    # Latitudes per column, zenith to nadir; the part boundaries are shared rows.
    top = lat_c[:, None] + (math.pi / 2 - lat_c[:, None]) * np.linspace(1.0, 0.0, CEILING_ROWS, endpoint=False)[None, :]
    walls = lat_c[:, None] + (lat_f - lat_c)[:, None] * np.linspace(0.0, 1.0, WALL_ROWS, endpoint=False)[None, :]
    bottom = lat_f[:, None] + (-math.pi / 2 - lat_f[:, None]) * np.linspace(0.0, 1.0, FLOOR_ROWS + 1)[None, :]
    lat = np.concatenate([top, walls, bottom], axis=1)  # (M, R)
    part = np.concatenate([np.zeros(CEILING_ROWS), np.ones(WALL_ROWS), np.full(FLOOR_ROWS + 1, 2)])
    M, R = lat.shape
    L = np.broadcast_to(lon[:, None], (M, R))
    horizontal = np.stack([np.sin(L), np.cos(L)], axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_cap = np.where(part[None, :] == 0, ceiling_z / np.sin(lat), floor_z / np.sin(lat))
    dist = np.where(part[None, :] == 1, r[:, None], t_cap * np.cos(lat))  # horizontal distance
    z = np.where(part[None, :] == 1, r[:, None] * np.tan(lat), np.where(part[None, :] == 0, ceiling_z, floor_z))
    vertices = np.concatenate([horizontal * dist[..., None], z[..., None]], axis=-1).reshape(-1, 3)
    uv = np.stack([L / (2 * math.pi) + 0.5, 0.5 + lat / math.pi], axis=-1).reshape(-1, 2)

    idx = np.arange(M * R).reshape(M, R)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    tri = vertices[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = np.linalg.norm(normal, axis=1)
    faces = faces[area > 1e-12]  # the pole fans' degenerate halves
    normal = normal[area > 1e-12]
    away = np.einsum("ij,ij->i", normal, vertices[faces].mean(axis=1)) > 0
    faces[away] = faces[away][:, ::-1]
    material = PBRMaterial(
        name="room",
        baseColorTexture=Image.fromarray(np.asarray(texture, np.uint8)),
        baseColorFactor=[255, 255, 255, 255],
        metallicFactor=0.0,
        roughnessFactor=1.0,
    )
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    mesh.visual = TextureVisuals(uv=uv, material=material)
    return mesh
