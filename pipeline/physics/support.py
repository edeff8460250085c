"""What each object stands on: the floor, the top of another object, or a wall.

Decided per placed object from its label's placement kind (`pipeline.priors.sizes`)
and the boxes of the placed objects (world frame, Z up, camera at the origin):

- wall-mounted labels (mirror, picture, wall TV, upper cabinet, radiator) hang on the
  wall behind them along the horizontal ray through their centre: the room layout's
  wall when one is known, else the far side of an against-wall object that ray
  crosses (a mirror over a sink cabinet hangs on the cabinet's wall); of several, the
  one nearest to the object's back. The object
  is scaled about the camera so that its back meets that wall (its image stays the
  same), as far as its size bound, the floor and the ceiling allow, then moved the
  rest of the way; on a layout wall it is first turned (at most 45 degrees) to lie
  flat against it.
- ceiling labels (a pendant lamp, a ceiling fan) are left where they are;
- a standing object (any but on-top-of labels) whose front is inside the room but
  whose footprint reaches through the layout wall behind it (the one its centre ray
  meets) is seen in front of that wall, so it stands inside: the image shows its
  front, not how deep it is. Without measured depth it is set against that wall,
  however far: an against-wall label first turned (at most 90 degrees) to put its
  width, the side across its front, along the wall; then the side most across the
  wall shrunk about the front face down to its label's lower bound; then moved along
  the wall's normal the rest of the way. An object whose front too is beyond the
  wall leaves the layout in doubt there and is not moved (physics may still push it
  by up to physics.max_move);
- every other object rests on the floor or on the top of an object under it (that
  covers UNDER_SHARE of its footprint); one that rests on neither is set on the
  highest such top below its middle, else on the floor (a chair tucked under a table stands on
  the floor: its footprint is under the table, its bottom far below the top).

`decide_supports` returns each object's support and its correction as a 4 x 4
transform applied on the left of its T.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.geometry.boxes import OrientedBox
from pipeline.physics.checks import UNDER_SHARE, resting_on
from pipeline.priors.sizes import size_range

#: A wall is looked for up to this far (m) behind a wall-mounted object's back.
WALL_REACH = 4.0
#: A standing object reaching less than this (m) through the wall behind it touches it.
CONTACT_TOL = 0.02
#: Scaling about the camera to reach a wall stays within these factors.
MIN_SCALE, MAX_SCALE = 0.5, 3.0


@dataclass(frozen=True)
class Support:
    """support: "floor", "wall", another object's name, or None (undecided);
    correction (4, 4): world transform applied on the left of the object's T;
    reason: in words."""

    support: str | None
    correction: np.ndarray
    reason: str


def _bottom(b: OrientedBox) -> float:
    return float(b.centre[2] - b.extents[2] / 2)


def _top(b: OrientedBox) -> float:
    return float(b.centre[2] + b.extents[2] / 2)


def centre_direction(b: OrientedBox) -> np.ndarray | None:
    """Unit horizontal direction from the camera to the box centre (None at the camera)."""
    centre = np.asarray(b.centre[:2], dtype=np.float64)
    dist = float(np.linalg.norm(centre))
    return None if dist < 1e-6 else centre / dist


def back_distance(b: OrientedBox, direction: np.ndarray) -> float:
    """How far along `direction` the box's footprint reaches (its back, seen from the camera)."""
    corners = np.asarray(b.footprint().exterior.coords)[:4]
    return float(np.max(corners @ direction))


def wall_distances(
    name: str, boxes: dict[str, OrientedBox], placements: dict[str, str | None], polygon: np.ndarray | None
) -> list[float]:
    """Distances along the horizontal ray through the object's centre to what can be the
    wall behind it: the layout's wall when there is a layout, else the far side of every
    against-wall object the ray crosses."""
    from shapely.geometry import LineString, Polygon

    direction = centre_direction(boxes[name])
    if direction is None:
        return []
    ray = LineString([(0.0, 0.0), tuple(100.0 * direction)])
    shapes = (
        [Polygon(np.asarray(polygon, dtype=np.float64)).exterior]
        if polygon is not None
        else [boxes[n].footprint().exterior for n in boxes if n != name and placements.get(n) == "against-wall"]
    )
    out = []
    for shape in shapes:
        hit = shape.intersection(ray)
        points = [g for g in getattr(hit, "geoms", [hit]) if not g.is_empty and g.geom_type == "Point"]
        if points:
            # The layout's nearest wall; an object's far side (where the ray leaves it).
            pick = min if polygon is not None else max
            out.append(pick(float(np.hypot(p.x, p.y)) for p in points))
    return out


def wall_behind(b: OrientedBox, polygon: np.ndarray | None) -> tuple[np.ndarray, np.ndarray] | None:
    """The layout wall the horizontal ray through the box's centre meets first (the wall
    the object is seen against): (edge vector (2,), the ray's hit point (2,)); None
    without a layout or a hit."""
    direction = centre_direction(b)
    if polygon is None or direction is None:
        return None
    p = np.asarray(polygon, dtype=np.float64)
    best = None
    for k in range(len(p)):
        a, e = p[k], p[(k + 1) % len(p)] - p[k]
        den = direction[0] * e[1] - direction[1] * e[0]
        if abs(den) < 1e-12:
            continue
        r = (a[0] * e[1] - a[1] * e[0]) / den
        s = (a[0] * direction[1] - a[1] * direction[0]) / den
        if r > 0 and -1e-9 <= s <= 1 + 1e-9 and (best is None or r < best[0]):
            best = (r, e)
    return None if best is None else (best[1], best[0] * direction)


def _turn(b: OrientedBox, delta: float) -> np.ndarray:
    """(4, 4) turn by delta (radians) about the box's vertical centre line."""
    c, s = np.cos(delta), np.sin(delta)
    C = np.eye(4)
    C[:2, :2] = [[c, -s], [s, c]]
    centre = np.asarray(b.centre[:2], dtype=np.float64)
    C[:2, 3] = centre - C[:2, :2] @ centre
    return C


def _square_to_wall(b: OrientedBox, polygon: np.ndarray | None) -> tuple[np.ndarray, float, tuple] | None:
    """(4, 4) turn about the box's vertical centre line that puts its sides parallel to
    the layout wall behind it (`wall_behind`; at most 45 degrees), that angle and the
    wall; None without a layout or a hit."""
    wall = wall_behind(b, polygon)
    if wall is None:
        return None
    wall_angle = float(np.arctan2(wall[0][1], wall[0][0]))
    delta = (wall_angle - b.yaw + np.pi / 4) % (np.pi / 2) - np.pi / 4
    return _turn(b, delta), float(delta), wall


def _into_room(b: OrientedBox, label: str, polygon: np.ndarray | None) -> tuple[np.ndarray, OrientedBox, str] | None:
    """(correction (4, 4), the corrected box, reason) for a standing object whose
    footprint reaches more than CONTACT_TOL through the layout wall behind it while its
    front is inside the room (module docstring); None otherwise."""
    wall = wall_behind(b, polygon)
    if wall is None:
        return None
    edge, point = wall
    n = np.array([edge[1], -edge[0]]) / max(float(np.linalg.norm(edge)), 1e-12)
    if float(n @ point) < 0:
        n = -n  # the normal pointing away from the camera
    w = float(n @ point)
    reach = np.asarray(b.footprint().exterior.coords)[:4] @ n
    if reach.max() - w <= CONTACT_TOL or reach.min() >= w:
        return None
    r = size_range(label)
    C, yaw, turned = np.eye(4), b.yaw, 0.0
    if r is not None and r.placement == "against-wall":
        # Its back to the wall: its width (the box's x, the asset's side across its front)
        # along the wall.
        turned = (float(np.arctan2(edge[1], edge[0])) - b.yaw + np.pi / 2) % np.pi - np.pi / 2
        C, yaw = _turn(b, turned), b.yaw + turned
    centre = np.r_[C[:2, :2] @ np.asarray(b.centre[:2]) + C[:2, 3], b.centre[2]]
    sides = np.asarray(b.extents, dtype=np.float64)
    box = OrientedBox(tuple(centre), tuple(sides), yaw)
    beyond = float((np.asarray(box.footprint().exterior.coords)[:4] @ n).max()) - w
    # The side most across the wall shrinks first (about the front face, which the image
    # shows), down to the label's lower bound; a move along the normal does the rest.
    axes = np.array([[np.cos(yaw), np.sin(yaw)], [-np.sin(yaw), np.cos(yaw)]])
    k = int(np.argmax(np.abs(axes @ n)))
    a = axes[k] * np.sign(axes[k] @ n)
    lo = r.bounds_for(sides)[0][k] if r is not None else sides[k]
    shrink = float(np.clip(beyond / float(a @ n), 0.0, max(sides[k] - lo, 0.0)))
    a3 = np.r_[a, 0.0]
    A = np.eye(4)
    A[:3, :3] -= (shrink / sides[k]) * np.outer(a3, a3)
    front = centre - a3 * sides[k] / 2
    A[:3, 3] = front - A[:3, :3] @ front
    move = beyond - shrink * float(a @ n)
    M = np.eye(4)
    M[:2, 3] = -move * n
    new_sides = sides.copy()
    new_sides[k] -= shrink
    new_centre = centre - a3 * shrink / 2 + M[:3, 3]
    reason = (
        f"{beyond:.2f} m through the wall behind it, its front inside the room: set against that wall "
        f"(turned {np.degrees(turned):+.0f} deg, {sides[k]:.2f} m across the wall -> {new_sides[k]:.2f} m, "
        f"moved {move:.2f} m)"
    )
    return M @ A @ C, OrientedBox(tuple(new_centre), tuple(new_sides), yaw), reason


def _flush(b: OrientedBox, C: np.ndarray, wall: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """C followed by the move along the wall's normal that puts the moved box's
    footprint just against the wall (edge vector, a point on it)."""
    edge, point = wall
    n = np.array([edge[1], -edge[0]]) / max(float(np.linalg.norm(edge)), 1e-12)
    if float(n @ point) < 0:
        n = -n  # the normal pointing away from the camera
    corners = np.asarray(b.footprint().exterior.coords)[:4]
    moved = corners @ C[:2, :2].T + C[:2, 3]
    gap = float(n @ point) - float(np.max(moved @ n))
    M = np.eye(4)
    M[:2, 3] = gap * n
    return M @ C


def _hang_on_wall(
    name: str,
    b: OrientedBox,
    label: str,
    walls: list[float],
    scale: bool = True,
    floor_z: float | None = None,
    ceiling_z: float | None = None,
) -> Support | None:
    direction = centre_direction(b)
    if direction is None or not walls:
        return None
    back = back_distance(b, direction)
    walls = [w for w in walls if 0.1 < w <= back + WALL_REACH]
    if not walls:
        return None
    wall = min(walls, key=lambda w: abs(w - back))
    k = float(np.clip(wall / max(back, 1e-6), MIN_SCALE, MAX_SCALE)) if scale else 1.0
    # Scaled about the camera, it must stay between floor and ceiling.
    top, bottom = _top(b), _bottom(b)
    if k > 1.0 and ceiling_z is not None and top > 1e-6:
        k = max(1.0, min(k, ceiling_z / top))
    if k > 1.0 and floor_z is not None and bottom < -1e-6:
        k = max(1.0, min(k, floor_z / bottom))
    C = np.diag([k, k, k, 1.0])
    C[:2, 3] = (wall - k * back) * direction  # what scaling about the camera did not cover
    bounds = size_range(label)
    if bounds is not None:
        C = _within_bounds(b, C, bounds, direction) @ C
    return Support("wall", C, f"hangs on the wall {wall:.2f} m away (scaled x{k:.2f} about the camera)")


def _within_bounds(b: OrientedBox, C: np.ndarray, bounds, direction: np.ndarray) -> np.ndarray:
    """(4, 4) world transform that brings box b, moved by C, within its label's bound by
    scaling along its own axes about its back (the side on the wall) and its vertical
    centre: a side along the view ray changes the image little, the others as little
    as the bound allows."""
    k = C[0, 0]
    sides = k * np.asarray(b.extents, dtype=np.float64)
    lo, hi = bounds.bounds_for(sides, factor=1.0)
    ratio = np.clip(sides, lo, hi) / sides
    if np.allclose(ratio, 1.0):
        return np.eye(4)
    c, s = np.cos(b.yaw), np.sin(b.yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    centre = C[:3, :3] @ np.asarray(b.centre) + C[:3, 3]
    # The anchor: on each horizontal box axis the face away from the camera.
    toward = R.T @ np.r_[direction, 0.0]
    anchor = centre + R @ (np.sign(toward) * sides / 2 * np.array([1.0, 1.0, 0.0]))
    A = np.eye(4)
    A[:3, :3] = R @ np.diag(ratio) @ R.T
    A[:3, 3] = anchor - A[:3, :3] @ anchor
    return A


def decide_supports(
    boxes: dict[str, OrientedBox],
    labels: dict[str, str],
    floor_z: float,
    polygon: np.ndarray | None = None,
    max_move: float | None = None,
    ceiling_z: float | None = None,
) -> dict[str, Support]:
    """Support of every object of `boxes` (module docstring). labels: name -> label.
    max_move: with measured depth, the objects' distances are measured, not guessed: a
    correction that would move an object farther than this (m) is not made (its
    support stays undecided), and a wall is reached by moving, never by scaling."""
    out = _supports(boxes, labels, floor_z, polygon, measured=max_move is not None, ceiling_z=ceiling_z)
    if max_move is None:
        return out
    for name, s in out.items():
        if float(np.linalg.norm(s.correction[:3, 3])) > max_move + 1e-9:
            out[name] = Support(
                None, np.eye(4), f"{s.reason}: more than {max_move:g} m from the measured placement, not moved"
            )
    return out


def _supports(
    boxes: dict[str, OrientedBox],
    labels: dict[str, str],
    floor_z: float,
    polygon: np.ndarray | None,
    measured: bool,
    ceiling_z: float | None,
) -> dict[str, Support]:
    placements = {n: (r.placement if (r := size_range(labels[n])) is not None else None) for n in boxes}
    out: dict[str, Support] = {}
    for name, b in boxes.items():
        if placements[name] == "ceiling":  # hangs from the ceiling: never set down
            out[name] = Support(None, np.eye(4), "hangs from the ceiling")
            continue
        if placements[name] == "wall-mounted":
            turn = _square_to_wall(b, polygon)
            if turn is not None:
                turned = OrientedBox(b.centre, b.extents, b.yaw + turn[1])
                s = _hang_on_wall(
                    name,
                    turned,
                    labels[name],
                    wall_distances(name, {**boxes, name: turned}, placements, polygon),
                    scale=not measured,
                    floor_z=floor_z,
                    ceiling_z=ceiling_z,
                )
                s = None if s is None else Support(s.support, _flush(b, s.correction @ turn[0], turn[2]), s.reason)
            else:
                s = _hang_on_wall(
                    name,
                    b,
                    labels[name],
                    wall_distances(name, boxes, placements, polygon),
                    scale=not measured,
                    floor_z=floor_z,
                    ceiling_z=ceiling_z,
                )
            out[name] = s or Support(None, np.eye(4), "no wall found behind it")
            continue
        into = None if measured or placements[name] == "on-top-of" else _into_room(b, labels[name], polygon)
        C0, b = (np.eye(4), b) if into is None else into[:2]
        note = "" if into is None else f"{into[2]}; "
        on = resting_on(name, {**boxes, name: b}, floor_z)
        if on is not None:
            out[name] = Support(on, C0, f"{note}rests there")
            continue
        bottom, fp = _bottom(b), b.footprint()
        # Tops below its middle can carry it (one above its bottom: it sank into its support).
        under = [
            (n, _top(o))
            for n, o in boxes.items()
            if n != name
            and _top(o) < float(b.centre[2])
            and fp.intersection(o.footprint()).area >= UNDER_SHARE * max(fp.area, 1e-9)
        ]
        target, z = max(under, key=lambda t: t[1]) if under else ("floor", floor_z)
        C = np.eye(4)
        C[2, 3] = z - bottom
        out[name] = Support(target, C @ C0, f"{note}set down {bottom - z:.2f} m onto {target}")
    return out
