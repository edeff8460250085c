"""The viewpoint of preview/novel_view.png: one that shows the objects.

From a top corner of the room (of the layout polygon's corners, CORNER_INSET metres in
towards the objects and CEILING_GAP below the ceiling, the one that sees every corner
of the placed objects' boxes in the narrowest view), looking at the centre of those
boxes, with a field of view wide enough for all of them (at least MIN_FOV_DEG, at
most MAX_FOV_DEG). Without a layout the
camera stands where the panorama's did, raised to the same height, behind the objects'
centre. Without placed objects, None (the background preview's own camera is used).
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.geometry.boxes import OrientedBox
from pipeline.geometry.camera import PinholeCamera
from pipeline.scene import Layout

CORNER_INSET = 0.3
CEILING_GAP = 0.3
#: Ceiling height (m above the floor) assumed when the layout has none.
DEFAULT_CEILING = 2.6
MIN_FOV_DEG, MAX_FOV_DEG = 60.0, 110.0
SIZE = (384, 256)


def objects_camera(
    layout: Layout | None, boxes: list[OrientedBox], camera_height: float, size: tuple[int, int] = SIZE
) -> PinholeCamera | None:
    """The preview camera (module docstring); world frame, Z up, camera at the origin."""
    if not boxes:
        return None
    corners = np.concatenate([_box_corners(b) for b in boxes])
    target = corners.mean(axis=0)
    ceiling = layout.ceiling_height if layout is not None and layout.ceiling_height else DEFAULT_CEILING
    z = -camera_height + max(float(ceiling) - CEILING_GAP, camera_height)
    if layout is not None and layout.polygon is not None:
        spots = []
        for corner in np.asarray(layout.polygon, dtype=np.float64):
            toward = target[:2] - corner
            spots.append(corner + CORNER_INSET * toward / max(float(np.linalg.norm(toward)), 1e-9))
    else:
        back = -target[:2] / max(float(np.linalg.norm(target[:2])), 1e-9)
        spots = [back]  # a step back from the panorama centre
    cameras = [_looking_at(np.array([x, y, z]), target, corners, size) for x, y in spots]
    return min(cameras, key=lambda c: (c[0], -np.linalg.norm(c[1].c2w[:3, 3] - target)))[1]


def _looking_at(
    position: np.ndarray, target: np.ndarray, corners: np.ndarray, size: tuple[int, int]
) -> tuple[float, PinholeCamera]:
    """(needed horizontal field of view in degrees, the camera at `position` looking at
    `target` with that field of view, clipped to [MIN_FOV_DEG, MAX_FOV_DEG])."""
    view = target - position
    for _ in range(3):  # look at the target, then twice at the middle of the boxes' extent in the view
        lon = math.degrees(math.atan2(view[0], view[1]))
        lat = math.degrees(math.atan2(view[2], math.hypot(view[0], view[1])))
        camera = PinholeCamera.look(lon, lat, 90.0, size[0], size[1], position=position)
        p = (corners - position) @ camera.c2w[:3, :3]
        if (p[:, 2] <= 1e-3).any():
            return 180.0, camera  # a corner behind the camera: the worst spot
        t = p[:, :2] / p[:, 2:3]
        mid = (t.min(axis=0) + t.max(axis=0)) / 2
        view = camera.c2w[:3, :3] @ np.array([mid[0], mid[1], 1.0])
    half = float(np.max(np.abs(t) * np.array([1.0, size[0] / size[1]])))
    need = 2.0 * math.degrees(math.atan(half * 1.1))
    fov = float(np.clip(need, MIN_FOV_DEG, MAX_FOV_DEG))
    return need, PinholeCamera.look(lon, lat, fov, size[0], size[1], position=position)


def _box_corners(b: OrientedBox) -> np.ndarray:
    """(8, 3) corners of a gravity-aligned box."""
    c, s = math.cos(b.yaw), math.sin(b.yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
    return np.asarray(b.centre) + (signs * np.asarray(b.extents) / 2) @ R.T
