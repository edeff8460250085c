"""HorizonNet's per-column output turned into a room: floor polygon (units of the camera
height h) and the ceiling's height ratio. Pure NumPy, no model.

Frames. HorizonNet's column u has longitude ((u + 0.5) / W - 0.5) 2 pi, and its floor
plan puts (sin u, cos u) ahead of the camera in that column (its `np_coor2xy`, with the
image rows flipped to make y point away): the same longitude, origin (the centre column)
and direction (increasing to the right, towards +X) as our equirectangular convention
(docs/conventions.md, section 2), so columns map to our longitudes unchanged. Its
boundaries are angles *below* the horizon (row = (angle / pi + 0.5) H - 0.5), so our
latitude is their negative.

The room, as the release's post-processing does it (re-implemented here):

1. The ceiling's height: every column sees the floor boundary at distance r = h / tan(-lat_f)
   and the ceiling boundary at height r tan(lat_c) above the camera; the ratio of that to h
   is averaged over the columns between its quartiles (robust to clutter).
2. Corners: the peaks of the corner probability (sigmoid of `cor`), more than PEAK_RADIUS
   of the width apart and above MIN_CORNER_PROB; fewer than four (Manhattan) or three
   (general) and the four strongest are taken regardless.
3. Between two corners is one wall; its floor points (r (sin lon, cos lon)) fit it.
   Manhattan: the walls run along the dominant yaw (the four-fold circular mean of the
   walls' directions) or across it, each the way its points spread least, at their median;
   two neighbouring walls of the same direction (one hides the other's end) are joined by
   a wall across them through the floor point at the corner between them. General: each
   wall is its points' principal line; near-parallel neighbours are joined alike.
4. Neighbouring walls meet at the polygon's corners, turned counter-clockwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipeline.errors import Pano3DError

#: Corners: peaks of a window 2.5 % of the width wide (the release's `r=0.05` of half the
#: width: 26 columns at 1024), so none closer than half that to a stronger one, and more
#: likely than MIN_CORNER_PROB.
PEAK_RADIUS = 0.0125
MIN_CORNER_PROB = 0.05
#: Boundaries are kept at least this many rows of the network's input from the horizon
#: and the poles (the release clips them likewise, to rows 1 .. H/2 - 1 and H/2 + 1 .. H - 2).
CLIP_ROWS = 1
#: Neighbouring general walls closer than this angle (degrees) are treated as parallel.
PARALLEL_DEG = 10.0


@dataclass(frozen=True)
class Columns:
    """HorizonNet's output in our frame, per column (W,): longitudes, floor-wall and
    ceiling-wall boundary latitudes (radians, up positive) and the corner probability."""

    lon: np.ndarray
    floor_lat: np.ndarray
    ceiling_lat: np.ndarray
    corner: np.ndarray


def columns(bon: np.ndarray, cor: np.ndarray, rows: int) -> Columns:
    """`Columns` of HorizonNet's bon (2, W) (ceiling, floor: radians below the horizon)
    and cor (1, W) or (W,) logits, from an input `rows` high (W = 2 rows)."""
    bon = np.asarray(bon, np.float64)
    W = bon.shape[1]
    lon = 2.0 * math.pi * ((np.arange(W) + 0.5) / W - 0.5)
    edge = math.pi * CLIP_ROWS / rows
    ceiling = np.clip(-bon[0], edge, 0.5 * math.pi - edge)
    floor = np.clip(-bon[1], -0.5 * math.pi + edge, -edge)
    corner = 1.0 / (1.0 + np.exp(-np.asarray(cor, np.float64).reshape(W)))
    return Columns(lon, floor, ceiling, corner)


def ceiling_ratio(c: Columns) -> float:
    """(ceiling height - h) / h: the columns' ratios averaged between their quartiles."""
    ratio = np.tan(c.ceiling_lat) / np.tan(-c.floor_lat)
    lo, hi = np.percentile(ratio, [25, 75])
    return float(ratio[(ratio >= lo) & (ratio <= hi)].mean())


def corner_columns(prob: np.ndarray, manhattan: bool) -> np.ndarray:
    """Sorted column indices of the corners (module docstring, step 2): greedy peaks,
    strongest first, none within PEAK_RADIUS x W columns (across the seam) of a stronger one."""
    W = len(prob)
    radius = max(1, int(round(PEAK_RADIUS * W)))
    order = np.argsort(-prob, kind="stable")
    taken: list[int] = []
    free = np.ones(W, bool)
    for u in order:
        if free[u]:
            taken.append(int(u))
            free[(np.arange(u - radius, u + radius + 1)) % W] = False
    strong = [u for u in taken if prob[u] > MIN_CORNER_PROB]
    if len(strong) < (4 if manhattan else 3):
        strong = taken[:4]
    return np.sort(np.array(strong, int))


def _principal(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(centroid, unit direction) of the points' principal line."""
    m = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - m, full_matrices=False)
    return m, vt[0]


def _segments(W: int, corners: np.ndarray) -> list[np.ndarray]:
    """Column indices of each wall: from one corner to the next, wrapping across the seam."""
    out = []
    for k, start in enumerate(corners):
        end = corners[(k + 1) % len(corners)]
        span = (end - start) % W or W
        out.append((start + np.arange(span + 1)) % W)
    return out


def _meet(p: np.ndarray, d: np.ndarray, q: np.ndarray, e: np.ndarray) -> np.ndarray:
    """Intersection of lines p + s d and q + t e (not parallel)."""
    s = np.linalg.solve(np.stack([d, -e], axis=1), q - p)[0]
    return p + s * d


def _manhattan_corners(pts: np.ndarray, walls: list[np.ndarray], corners: np.ndarray) -> list[np.ndarray]:
    dirs = [_principal(pts[w])[1] for w in walls]
    weights = np.array([len(w) for w in walls], np.float64)
    theta = np.array([math.atan2(d[1], d[0]) for d in dirs])
    yaw = float(np.angle(np.sum(weights * np.exp(4j * theta)))) / 4.0
    c, s = math.cos(yaw), math.sin(yaw)
    q = pts @ np.array([[c, -s], [s, c]])  # the floor points in the room's axes
    kinds, values = [], []
    for w in walls:
        spread = [np.median(np.abs(q[w, a] - np.median(q[w, a]))) for a in (0, 1)]
        a = int(np.argmin(spread))  # 0: a wall x = const, 1: y = const
        kinds.append(a)
        values.append(float(np.median(q[w, a])))
    out = []
    n = len(walls)
    for k in range(n):
        j = (k + 1) % n
        if kinds[k] != kinds[j]:
            xy = [0.0, 0.0]
            xy[kinds[k]], xy[kinds[j]] = values[k], values[j]
            out.append(np.array(xy))
        else:  # joined across, through the floor point at the corner between them
            a, at = kinds[k], q[corners[j], 1 - kinds[k]]
            for v in (values[k], values[j]):
                xy = [0.0, 0.0]
                xy[a], xy[1 - a] = v, at
                out.append(np.array(xy))
    return [np.array([[c, s], [-s, c]]).T @ p for p in out]


def _general_corners(pts: np.ndarray, walls: list[np.ndarray], corners: np.ndarray) -> list[np.ndarray]:
    lines = [_principal(pts[w]) for w in walls]
    out = []
    n = len(walls)
    for k in range(n):
        (p, d), (q, e) = lines[k], lines[(k + 1) % n]
        if abs(d[0] * e[1] - d[1] * e[0]) > math.sin(math.radians(PARALLEL_DEG)):
            out.append(_meet(p, d, q, e))
        else:  # the floor point at the corner, projected on either wall
            at = pts[corners[(k + 1) % n]]
            out += [p + d * float((at - p) @ d), q + e * float((at - q) @ e)]
    return out


def floor_polygon(c: Columns, manhattan: bool = True) -> np.ndarray:
    """(N, 2) floor polygon in world x-y, units of the camera height, counter-clockwise
    (module docstring, steps 2-4). Raises Pano3DError when no polygon comes out."""
    r = 1.0 / np.tan(-c.floor_lat)
    pts = np.stack([r * np.sin(c.lon), r * np.cos(c.lon)], axis=1)
    corners = corner_columns(c.corner, manhattan)
    if len(corners) < 3:
        raise Pano3DError(f"HorizonNet found {len(corners)} wall corner(s); a room needs at least 3")
    walls = _segments(len(c.lon), corners)
    found = (_manhattan_corners if manhattan else _general_corners)(pts, walls, corners)
    poly = [found[0]]
    for p in found[1:]:
        if np.linalg.norm(p - poly[-1]) > 1e-6:
            poly.append(p)
    if len(poly) > 1 and np.linalg.norm(poly[0] - poly[-1]) <= 1e-6:
        poly.pop()
    if len(poly) < 3:
        raise Pano3DError("HorizonNet's walls meet in fewer than 3 corners")
    # Corners follow increasing longitude: clockwise seen from above (+X is lon +90 deg).
    return np.array(poly[::-1])
