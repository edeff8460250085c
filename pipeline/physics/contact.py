"""Contact physics on gravity-aligned object boxes (world frame, metres, Z up).

Three corrections, computed as translations (n, 3) for all objects at once:

1. Floor: an object whose bottom is less than FLOOR_SNAP above the floor, or below
   it (nothing sinks into the floor), is set on the floor.
2. Interpenetration: every overlapping pair is separated along its minimal
   translation vector (separating-axis test on the footprints, and the vertical
   axis); a horizontal push is split equally between the two (the least total
   squared motion), a vertical one lifts the upper object (supports never sink).
   The pushes of all pairs are computed from the same configuration and summed
   (Jacobi iterations), so the result does not depend on the objects' order - unlike
   the authors' release, which resolves pairs one after another.
3. Room: footprint corners outside the room polygon (when a layout gives one) are
   pushed back to its boundary - unless that takes more than max_move (the layout,
   not the object, is wrong there).

Each object's total move is bounded by max_move (its direction kept), so a badly
placed object is never thrown across the room; what remains is reported.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipeline.geometry.boxes import OrientedBox

FLOOR_SNAP = 0.1
#: Overlaps thinner than this (m) are contact, not interpenetration.
EPS = 0.005
ITERATIONS = 25


@dataclass(frozen=True)
class Settled:
    """moves (n, 3) translations; on_floor (n,) set on the floor; clamped (n,) bounded
    by max_move; overlaps: pairs (i, j) still interpenetrating afterwards."""

    moves: np.ndarray
    on_floor: np.ndarray
    clamped: np.ndarray
    overlaps: list[tuple[int, int]]


def corners(box: OrientedBox) -> np.ndarray:
    """(4, 2) footprint corners of a box."""
    return np.asarray(box.footprint().exterior.coords)[:4]


def _axes(box: OrientedBox) -> np.ndarray:
    c, s = math.cos(box.yaw), math.sin(box.yaw)
    return np.array([[c, s], [-s, c]])


def shifted(box: OrientedBox, move: np.ndarray) -> OrientedBox:
    return OrientedBox(tuple(np.asarray(box.centre) + move), box.extents, box.yaw)


def push(a: OrientedBox, b: OrientedBox) -> np.ndarray | None:
    """Minimal translation (3,) that moves b out of a, or None when they do not
    interpenetrate by more than EPS (separating-axis test, footprints + vertical)."""
    za = (a.centre[2] - a.extents[2] / 2, a.centre[2] + a.extents[2] / 2)
    zb = (b.centre[2] - b.extents[2] / 2, b.centre[2] + b.extents[2] / 2)
    up, down = za[1] - zb[0], zb[1] - za[0]
    if min(up, down) <= EPS:
        return None
    best = np.array([0.0, 0.0, up if up <= down else -down])
    ca, cb = corners(a), corners(b)
    for axis in np.vstack([_axes(a), _axes(b)]):
        pa, pb = ca @ axis, cb @ axis
        forward, backward = pa.max() - pb.min(), pb.max() - pa.min()
        if min(forward, backward) <= EPS:
            return None
        depth = min(forward, backward)
        if depth < np.linalg.norm(best):
            best = np.r_[axis * (forward if forward <= backward else -backward), 0.0]
    return best


def _inside_push(box: OrientedBox, polygon) -> np.ndarray:
    """(3,) translation bringing the footprint's outside corners back to the polygon's boundary."""
    from shapely.geometry import Point

    best = np.zeros(3)
    for x, y in corners(box):
        p = Point(x, y)
        if polygon.covers(p):
            continue
        q = polygon.exterior.interpolate(polygon.exterior.project(p))
        v = np.array([q.x - x, q.y - y, 0.0])
        if np.linalg.norm(v) > np.linalg.norm(best):
            best = v
    return best


def _bounded(moves: np.ndarray, max_move: float) -> tuple[np.ndarray, np.ndarray]:
    """Moves (n, 3) shortened to at most max_move each (direction kept), and which were."""
    norm = np.linalg.norm(moves, axis=1)
    over = norm > max_move
    scale = np.where(over, max_move / np.maximum(norm, 1e-12), 1.0)
    return moves * scale[:, None], over


def settle(boxes: list[OrientedBox], floor_z: float, max_move: float = 0.3, room: np.ndarray | None = None) -> Settled:
    """Moves of every box (module docstring); room: (N, 2) floor polygon or None."""
    from shapely.geometry import Polygon

    n = len(boxes)
    moves = np.zeros((n, 3))
    bottoms = np.array([b.centre[2] - b.extents[2] / 2 for b in boxes]) if n else np.zeros(0)
    on_floor = bottoms < floor_z + FLOOR_SNAP
    moves[on_floor, 2] = floor_z - bottoms[on_floor]
    moves, clamped = _bounded(moves, max_move)
    polygon = Polygon(room) if room is not None else None
    for _ in range(ITERATIONS):
        current = [shifted(b, m) for b, m in zip(boxes, moves)]
        delta = np.zeros((n, 3))
        for i in range(n):
            for j in range(i + 1, n):
                v = push(current[i], current[j])
                if v is None:
                    continue
                if v[2] != 0.0:
                    # vertical: the upper one is lifted; v moves j, so j is upper when v points up
                    if v[2] > 0:
                        delta[j] += v
                    else:
                        delta[i] -= v
                else:
                    delta[i] -= v / 2
                    delta[j] += v / 2
        if polygon is not None:
            for i, box in enumerate(current):
                wall = _inside_push(box, polygon)
                # An object deeper in the wall than any allowed move says the layout is
                # wrong there, not the object: it is left where it is.
                if np.linalg.norm(wall) <= max_move:
                    delta[i] += wall
        if not delta.any():
            break
        moves, over = _bounded(moves + delta, max_move)
        clamped |= over
        if over.any() and np.allclose(delta[~over], 0.0):
            break  # only bounded objects still want to move: they cannot
    final = [shifted(b, m) for b, m in zip(boxes, moves)]
    overlaps = [(i, j) for i in range(n) for j in range(i + 1, n) if push(final[i], final[j]) is not None]
    return Settled(moves, on_floor, clamped, overlaps)
