"""Gravity-aligned oriented boxes (centre, extents, yaw about world +Z): the boxes of
placed objects that the metrics (IoU-B), the physics checks, the room layout and the
export share."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import trimesh
from shapely.geometry import Polygon

from pipeline.errors import Pano3DError


def as_points(X: np.ndarray, name: str) -> np.ndarray:
    """X as a float64 (N, 3) array with N >= 1, or a Pano3DError naming it."""
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 3 or len(X) == 0:
        raise Pano3DError(f"{name} must be a non-empty (N, 3) point array, got shape {X.shape}")
    return X


@dataclass(frozen=True)
class OrientedBox:
    """A gravity-aligned box: centre (3,) world metres, extents (3,) full side lengths along
    the box's own x, y, z axes, yaw (radians) the counter-clockwise turn about world +Z
    taking world x to the box's x axis (the box's z axis is world z)."""

    centre: tuple[float, float, float]
    extents: tuple[float, float, float]
    yaw: float

    def footprint(self) -> Polygon:
        """The box's floor rectangle in world x-y."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        hx, hy = self.extents[0] / 2.0, self.extents[1] / 2.0
        corners = [(-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy)]
        return Polygon([(self.centre[0] + c * x - s * y, self.centre[1] + s * x + c * y) for x, y in corners])

    @property
    def volume(self) -> float:
        return float(np.prod(self.extents))


def box_iou(box_a: OrientedBox, box_b: OrientedBox) -> float:
    """Exact volumetric IoU of two gravity-aligned boxes (0 when the union is empty)."""
    z_overlap = min(box_a.centre[2] + box_a.extents[2] / 2, box_b.centre[2] + box_b.extents[2] / 2) - max(
        box_a.centre[2] - box_a.extents[2] / 2, box_b.centre[2] - box_b.extents[2] / 2
    )
    intersection = box_a.footprint().intersection(box_b.footprint()).area * max(z_overlap, 0.0)
    union = box_a.volume + box_b.volume - intersection
    return float(intersection / union) if union > 0.0 else 0.0


def oriented_box_from_points(points: np.ndarray, yaw: float) -> OrientedBox:
    """The tightest gravity-aligned box with the given yaw around points (N, 3)."""
    P = as_points(points, "points")
    c, s = math.cos(yaw), math.sin(yaw)
    to_box = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # world -> box axes
    local = P @ to_box.T
    lo, hi = local.min(axis=0), local.max(axis=0)
    centre = to_box.T @ ((lo + hi) / 2.0)
    return OrientedBox(tuple(centre.tolist()), tuple((hi - lo).tolist()), float(yaw))


def yaw_of_transform(T: np.ndarray) -> float:
    """Yaw (radians) of an object transform T (4, 4): the heading of its local x axis on
    the floor, or of its local y axis (minus 90 deg) when x points straight up or down."""
    A = np.asarray(T, dtype=np.float64)[:3, :3]
    x, y = A[:2, 0], A[:2, 1]
    if np.hypot(x[0], x[1]) > 1e-6 * np.linalg.norm(A[:, 0]):
        return math.atan2(x[1], x[0])
    return math.atan2(y[1], y[0]) - math.pi / 2.0


def oriented_box_of_mesh(mesh: trimesh.Trimesh, T: np.ndarray) -> OrientedBox:
    """World box of a local-frame mesh placed by T (4, 4): yaw from T, extents of the
    transformed vertices in that yaw's frame (exact for an upright T)."""
    T = np.asarray(T, dtype=np.float64)
    world = np.asarray(mesh.vertices, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]
    return oriented_box_from_points(world, yaw_of_transform(T))
