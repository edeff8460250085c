"""Plausibility checks of a composed scene's objects, as a person would judge them.

Four checks per placed object (world frame, Z up, floor at z = -camera_height):

- visible: its re-rendered silhouette from the panorama centre overlaps its input
  mask with IoU >= VISIBLE_IOU (`ObjectResult.mask_iou`, set by the export stage);
- size: every side of its box within its label's bound (`pipeline.priors.sizes`);
- supported: its bottom is on the floor, on the top of another object under it, or,
  for a wall-mounted label, its back meets a wall: the room layout's, or the far side
  of an against-wall object it hangs over; for a ceiling label, its top at the
  ceiling (within the tolerances below);
- inside: at least INSIDE_SHARE of its footprint lies in the layout polygon (grown by
  ROOM_MARGIN) and its box between floor and ceiling (within ROOM_MARGIN).

`scene_checks` is what the real-photo benchmark scores and what the export stage
turns into per-object warnings.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.geometry.boxes import OrientedBox, oriented_box_of_mesh
from pipeline.priors.sizes import size_range
from pipeline.scene import Layout, ObjectResult

VISIBLE_IOU = 0.3
#: A bottom this close (m) to the floor or to a top under it rests there.
SUPPORT_TOL = 0.1
#: A wall-mounted object whose footprint is this close (m) to a layout wall hangs on it.
WALL_TOL = 0.15
#: Share of an object's footprint under another's top for that top to carry it.
UNDER_SHARE = 0.3
INSIDE_SHARE = 0.9
ROOM_MARGIN = 0.1


@dataclass
class ObjectCheck:
    """One object's four checks (None: not decidable) and the reasons of the failed ones."""

    name: str
    label: str
    visible: bool | None
    size: bool | None
    supported: bool | None
    inside: bool | None
    support: str | None = None
    reasons: list[str] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return bool(self.visible and self.size and self.supported and self.inside)


def _placed_boxes(objects: list[ObjectResult]) -> dict[str, OrientedBox]:
    return {
        o.name: oriented_box_of_mesh(o.asset.mesh, o.T)
        for o in objects
        if o.status == "placed" and o.T is not None and o.asset is not None and o.asset.mesh is not None
    }


def _bottom(b: OrientedBox) -> float:
    return float(b.centre[2] - b.extents[2] / 2)


def _top(b: OrientedBox) -> float:
    return float(b.centre[2] + b.extents[2] / 2)


def resting_on(name: str, boxes: dict[str, OrientedBox], floor_z: float) -> str | None:
    """ "floor", the name of the object whose top carries it, or None."""
    b = boxes[name]
    bottom = _bottom(b)
    if abs(bottom - floor_z) <= SUPPORT_TOL:
        return "floor"
    fp = b.footprint()
    best, share = None, UNDER_SHARE
    for other, ob in boxes.items():
        if other == name or abs(bottom - _top(ob)) > SUPPORT_TOL:
            continue
        s = fp.intersection(ob.footprint()).area / max(fp.area, 1e-9)
        if s >= share:
            best, share = other, s
    return best


def on_wall(
    name: str, boxes: dict[str, OrientedBox], placements: dict[str, str | None], polygon: np.ndarray | None
) -> bool:
    """Whether the object's footprint is within WALL_TOL of a layout wall, or its back,
    along the ray through its centre, within WALL_TOL of the far side of an against-wall
    object (`pipeline.physics.support.wall_distances`)."""
    from pipeline.physics.support import back_distance, centre_direction, wall_distances

    direction = centre_direction(boxes[name])
    if direction is None:
        return False
    if polygon is not None:
        from shapely.geometry import Polygon

        if float(Polygon(np.asarray(polygon, dtype=np.float64)).exterior.distance(boxes[name].footprint())) <= WALL_TOL:
            return True
    back = back_distance(boxes[name], direction)
    return any(abs(w - back) <= WALL_TOL for w in wall_distances(name, boxes, placements, None))


def inside_room(b: OrientedBox, layout: Layout | None, floor_z: float) -> bool | None:
    if layout is None or layout.polygon is None:
        return None
    from shapely.geometry import Polygon

    room = Polygon(np.asarray(layout.polygon, dtype=np.float64)).buffer(ROOM_MARGIN)
    fp = b.footprint()
    share = fp.intersection(room).area / max(fp.area, 1e-9)
    ok = share >= INSIDE_SHARE and _bottom(b) >= floor_z - ROOM_MARGIN
    if layout.ceiling_height is not None:
        ok = ok and _top(b) <= floor_z + float(layout.ceiling_height) + ROOM_MARGIN
    return bool(ok)


def scene_checks(objects: list[ObjectResult], layout: Layout | None, camera_height: float) -> list[ObjectCheck]:
    """ObjectCheck of every object in order; a failed object fails every check."""
    floor_z = -float(camera_height)
    boxes = _placed_boxes(objects)
    placements = {o.name: (r.placement if (r := size_range(o.label)) is not None else None) for o in objects}
    polygon = None if layout is None or layout.polygon is None else np.asarray(layout.polygon, dtype=np.float64)
    out = []
    for o in objects:
        b = boxes.get(o.name)
        if b is None:
            out.append(ObjectCheck(o.name, o.label, False, False, False, False, reasons=[o.error or "not placed"]))
            continue
        reasons = []
        visible = None if o.mask_iou is None else bool(o.mask_iou >= VISIBLE_IOU)
        if visible is False:
            reasons.append(f"invisible from the camera: silhouette IoU {o.mask_iou:.2f} with its mask")
        r = size_range(o.label)
        if r is None:
            size, bad = None, []
        else:
            bad = r.violations(np.asarray(b.extents))
            size = not bad
            if bad:
                reasons.append(f"size outside the range of {r.label!r}: " + "; ".join(bad))
        wall = r is not None and r.placement == "wall-mounted" and on_wall(o.name, boxes, placements, polygon)
        support = "wall" if wall else resting_on(o.name, boxes, floor_z)
        ceiling = None if layout is None or layout.ceiling_height is None else floor_z + float(layout.ceiling_height)
        if (
            support is None
            and r is not None
            and r.placement == "ceiling"
            and ceiling is not None
            and abs(_top(b) - ceiling) <= SUPPORT_TOL
        ):
            support = "ceiling"
        if support is None:
            reasons.append(f"floating: bottom {_bottom(b) - floor_z:.2f} m above the floor, on nothing")
        inside = inside_room(b, layout, floor_z)
        if inside is False:
            reasons.append("outside the room")
        out.append(ObjectCheck(o.name, o.label, visible, size, support is not None, inside, support, reasons))
    return out
