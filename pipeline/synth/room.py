"""The empty room of a synthetic scene: floor polygon, walls, ceiling, doors and
windows, as textured meshes in the world frame (camera at the origin, +Z up).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh
from PIL import Image
from shapely.geometry import Point, Polygon
from trimesh.visual import TextureVisuals
from trimesh.visual.material import PBRMaterial

from pipeline.synth import textures


@dataclass(frozen=True)
class Room:
    """A room in the world frame.

    polygon (N, 2) floor corners, counter-clockwise seen from above, world x-y metres.
    height: floor to ceiling, metres. camera_height: the camera above the floor, so the
    floor is z = -camera_height and the ceiling z = height - camera_height.
    """

    polygon: np.ndarray
    height: float
    camera_height: float
    openings: tuple = field(default=())  # (kind, wall index, centre along wall m, width m, z0, z1)

    @property
    def floor_z(self) -> float:
        return -self.camera_height

    @property
    def ceiling_z(self) -> float:
        return self.height - self.camera_height

    @property
    def shape(self) -> Polygon:
        return Polygon(self.polygon)

    def walls(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Per wall: start (2,), end (2,), inward unit normal (2,)."""
        out = []
        n = len(self.polygon)
        for i in range(n):
            a, b = self.polygon[i], self.polygon[(i + 1) % n]
            d = (b - a) / np.linalg.norm(b - a)
            out.append((a, b, np.array([-d[1], d[0]])))  # CCW: interior on the left
        return out


def random_polygon(rng: np.random.Generator, l_shaped: bool) -> np.ndarray:
    """Room corners in a room-local frame with one corner at the origin, CCW, metres.

    Sides 2.5-8 m; an L-shape removes a corner rectangle of 30-50 % of each side.
    """
    w, d = rng.uniform(3.0, 8.0), rng.uniform(2.5, 7.0)
    if not l_shaped or min(w, d) < 3.5:
        return np.array([[0, 0], [w, 0], [w, d], [0, d]], dtype=np.float64)
    cw, cd = w * rng.uniform(0.3, 0.5), d * rng.uniform(0.3, 0.5)
    return np.array([[0, 0], [w, 0], [w, d - cd], [w - cw, d - cd], [w - cw, d], [0, d]], dtype=np.float64)


def random_camera_xy(rng: np.random.Generator, polygon: np.ndarray, wall_clearance: float = 0.8) -> np.ndarray:
    """A random point inside the polygon at least `wall_clearance` from every wall."""
    inner = Polygon(polygon).buffer(-wall_clearance)
    if inner.is_empty:
        raise ValueError("room too small for the camera clearance")
    x0, y0, x1, y1 = inner.bounds
    for _ in range(1000):
        p = rng.uniform([x0, y0], [x1, y1])
        if inner.contains(Point(p)):
            return p
    raise ValueError("could not place the camera")


def _quad(corners: np.ndarray, image: np.ndarray, name: str) -> trimesh.Trimesh:
    """A textured quad from 4 corners (3D, order: uv (0,0), (1,0), (1,1), (0,1)), facing
    the side from which the corners run counter-clockwise."""
    mesh = trimesh.Trimesh(vertices=corners, faces=[[0, 1, 2], [0, 2, 3]], process=False)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float64)
    mesh.visual = _textured(uv, image)
    mesh.metadata["name"] = name
    return mesh


def _textured(uv: np.ndarray, image: np.ndarray) -> TextureVisuals:
    # An explicit white factor: trimesh's SimpleMaterial would tint the texture grey.
    material = PBRMaterial(
        baseColorTexture=Image.fromarray(image),
        baseColorFactor=[255, 255, 255, 255],
        metallicFactor=0.0,
        roughnessFactor=1.0,
    )
    return TextureVisuals(uv=uv, material=material)


def _polygon_surface(polygon: np.ndarray, z: float, image: np.ndarray, up: bool, name: str) -> trimesh.Trimesh:
    """The floor or ceiling polygon triangulated, UVs over the polygon's bounding box."""
    from shapely.ops import triangulate

    poly = Polygon(polygon)
    tris = [t for t in triangulate(poly) if poly.contains(t.representative_point())]
    corners: list[np.ndarray] = []
    faces: list[list[int]] = []
    for t in tris:
        c = np.asarray(t.exterior.coords)[:3]
        # counter-clockwise from above faces up; reverse for the ceiling (faces down)
        e1, e2 = c[1] - c[0], c[2] - c[0]
        if (e1[0] * e2[1] - e1[1] * e2[0] > 0) != up:
            c = c[::-1]
        faces.append([len(corners), len(corners) + 1, len(corners) + 2])
        corners.extend(c)
    verts = np.asarray(corners)
    lo, hi = verts.min(0), verts.max(0)
    uv = (verts - lo) / (hi - lo)
    mesh = trimesh.Trimesh(np.column_stack([verts, np.full(len(verts), z)]), faces, process=False)
    mesh.visual = _textured(uv, image)
    mesh.metadata["name"] = name
    return mesh


def room_meshes(room: Room, rng: np.random.Generator) -> list[trimesh.Trimesh]:
    """Floor, ceiling, one textured quad per wall and door/window panels (world frame)."""
    poly = room.polygon
    lo, hi = poly.min(0), poly.max(0)
    size = hi - lo
    floor_kind = rng.choice(["wood", "tiles"])
    if floor_kind == "wood":
        floor_img = textures.wood_floor(rng, size[0], size[1])
    else:
        floor_img = textures.tiles(rng, size[0], size[1])
    meshes = [
        _polygon_surface(poly, room.floor_z, floor_img, up=True, name="floor"),
        _polygon_surface(
            poly,
            room.ceiling_z,
            textures.plaster(rng, size[0], size[1], base=np.array([246, 246, 244], np.float32)),
            up=False,
            name="ceiling",
        ),
    ]
    wall_base = rng.choice(
        np.array(
            [[236, 230, 218], [222, 226, 230], [240, 236, 226], [214, 222, 208], [230, 214, 200], [200, 210, 222]],
            dtype=np.float32,
        )
    )
    z0, z1 = room.floor_z, room.ceiling_z
    for i, (a, b, _) in enumerate(room.walls()):
        length = float(np.linalg.norm(b - a))
        img = textures.plaster(rng, length, room.height, base=wall_base)
        # seen from inside (left of a->b), corners a-bottom, b-bottom, b-top, a-top run CCW
        corners = np.array([[*a, z0], [*b, z0], [*b, z1], [*a, z1]])
        meshes.append(_quad(corners, img, f"wall_{i}"))
    walls = room.walls()
    for kind, wi, centre, width, oz0, oz1 in room.openings:
        a, b, n = walls[wi]
        d = (b - a) / np.linalg.norm(b - a)
        p0 = a + d * (centre - width / 2) + n * 0.01
        p1 = a + d * (centre + width / 2) + n * 0.01
        img = textures.door(rng, width, oz1 - oz0) if kind == "door" else textures.window(rng, width, oz1 - oz0)
        corners = np.array([[*p0, z0 + oz0], [*p1, z0 + oz0], [*p1, z0 + oz1], [*p0, z0 + oz1]])
        meshes.append(_quad(corners, img, f"{kind}_{wi}"))
    return meshes


def random_openings(rng: np.random.Generator, room: Room) -> tuple:
    """A door on one wall and up to two windows on others (none overlapping)."""
    walls = room.walls()
    lengths = [float(np.linalg.norm(b - a)) for a, b, _ in walls]
    order = rng.permutation(len(walls))
    out = []
    for k, wi in enumerate(order[:3]):
        L = lengths[wi]
        kind = "door" if k == 0 else "window"
        width = 0.9 if kind == "door" else float(rng.uniform(0.8, 1.6))
        if L < width + 0.6:
            continue
        centre = float(rng.uniform(width / 2 + 0.3, L - width / 2 - 0.3))
        z0, z1 = (0.0, 2.05) if kind == "door" else (0.9, min(0.9 + rng.uniform(0.9, 1.4), room.height - 0.2))
        out.append((kind, int(wi), centre, width, z0, z1))
    return tuple(out)
