"""A camera standing in a doorway: the small room it looks into (issue 18).

A room is photographed from inside it. A panorama taken from the doorway of a closet,
a pantry or a small washroom is taken there because there is no space to stand inside,
and the room meant (and the one a human layout draws, closed across the opening) is
that small room. From the doorway the boundary tracer sees both spaces, and the wall
fit returns their union, several times the small room's floor.

What gives the doorway away: both jambs of the opening stand within a few decimetres
of the camera. A vertical edge r metres away spans the latitudes -atan(h / r) to
atan((c - h) / r) (camera h above the floor, ceiling c), so a jamb's edge runs far
towards both poles, while the corners of a room seen from inside it stop near the
horizon. `near_edges` finds the columns where a strong vertical edge covers both
NEAR_BANDS_DEG latitude bands (an edge within about 0.5 m of a camera 1.4 - 1.6 m high);
`doorway_room` then cuts the fitted floor polygon along the opening (the axis through
the camera between two such edges at least MIN_JAMB_SEPARATION_DEG apart) and keeps
the smaller side when it is a small room (at most MAX_SMALL_ROOM_H2 h^2 and
MAX_SMALL_SHARE of the fitted floor) whose opening is narrower than the room behind
the camera (MIN_WIDER).
"""

from __future__ import annotations

import itertools
import math

import numpy as np
from shapely.geometry import Point, Polygon
from shapely.geometry.base import BaseGeometry
from shapely.geometry.polygon import orient

from pipeline.background.boundaries import smoothed_lab
from pipeline.geometry.equirect import wrap_lon

#: Latitude bands (degrees, above and below the horizon) a near vertical edge covers.
NEAR_BANDS_DEG = ((40.0, 62.0), (40.0, 65.0))
#: A strong edge: horizontal colour contrast in the image's top EDGE_SHARE.
EDGE_SHARE = 0.15
#: Share of each band's visible rows that must hold the edge; bands with fewer than
#: MIN_VISIBLE of their rows visible (masked objects, pole caps) do not count.
MIN_COVER = 0.7
MIN_VISIBLE = 0.5
#: Edges closer than this (degrees) are one edge.
EDGE_SEPARATION_DEG = 7.0
#: The camera stands between the jambs: they are at least this far apart in azimuth.
MIN_JAMB_SEPARATION_DEG = 90.0
#: The kept side reaches this far (metres) behind the camera, so that it holds it; the
#: cut leaves strips of the larger space along the opening's line thinner than twice
#: SLIVER (metres), which are taken off.
CAMERA_MARGIN = 0.05
SLIVER = 0.04
#: The smaller side is a small room (closet, pantry, washroom) up to this floor area,
#: in units of the camera height squared (3.4 m^2 at 1.5 m), and at most this share of
#: the floor fitted (a small room cut in two by near edges inside it stays whole).
MAX_SMALL_ROOM_H2 = 1.5
MAX_SMALL_SHARE = 1.0 / 3.0
#: The opening is narrower than the room behind the camera: along the opening's line
#: (between WIDTH_BAND metres from the camera on either side), the larger side is at
#: least MIN_WIDER times as wide as the small room. Across a corridor between two facing
#: door frames both sides are as wide, and nothing is cut.
WIDTH_BAND = (0.1, 0.3)
MIN_WIDER = 1.25


def near_edges(rgb: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """(K,) longitudes (radians, conventions 2) of the vertical edges near the camera in
    an upright (h, 2h, 3) uint8 panorama; visible: (h, 2h) bool, False on masked pixels.
    Strongest first."""
    h, w = rgb.shape[:2]
    lab = smoothed_lab(rgb)
    contrast = np.linalg.norm(np.roll(lab, -1, axis=1) - np.roll(lab, 1, axis=1), axis=-1)
    # An edge between two columns shows in both; a one-column slack keeps it whole.
    contrast = np.maximum(contrast, np.maximum(np.roll(contrast, 1, axis=1), np.roll(contrast, -1, axis=1)))
    seen = visible & np.roll(visible, 1, axis=1) & np.roll(visible, -1, axis=1)
    if not seen.any():
        return np.zeros(0)
    strong = (contrast > np.quantile(contrast[seen], 1.0 - EDGE_SHARE)) & seen
    lat = np.degrees(0.5 * math.pi - (np.arange(h) + 0.5) * math.pi / h)
    cover = np.ones(w)
    for sign, (lo, hi) in zip((1.0, -1.0), NEAR_BANDS_DEG):
        band = (sign * lat > lo) & (sign * lat < hi)
        rows = seen[band].sum(axis=0)
        share = np.where(rows >= MIN_VISIBLE * band.sum(), strong[band].sum(axis=0) / np.maximum(rows, 1), 0.0)
        cover = np.minimum(cover, share)
    picked: list[int] = []
    apart = EDGE_SEPARATION_DEG / 360.0 * w
    for col in np.argsort(-cover, kind="stable"):
        if cover[col] < MIN_COVER:
            break
        if all(min(abs(col - p), w - abs(col - p)) > apart for p in picked):
            picked.append(int(col))
    return -math.pi + (np.array(picked, np.float64) + 0.5) * 2.0 * math.pi / w


def _axis(lon_a: float, lon_b: float) -> np.ndarray:
    """(2,) world x-y unit direction of the line through the camera that best joins the
    directions lon_a and lon_b (the second taken backwards)."""
    a = np.array([math.sin(lon_a), math.cos(lon_a)])
    b = -np.array([math.sin(lon_b), math.cos(lon_b)])
    m = a + b
    return m / np.linalg.norm(m)


def _half_plane(d: np.ndarray, n: np.ndarray, far: float) -> Polygon:
    """The half-plane on the n side of the line along d that passes CAMERA_MARGIN behind
    the camera, as a square `far` metres across (d, n: (2,) orthogonal unit vectors)."""
    base = -CAMERA_MARGIN * n
    return Polygon([base - far * d, base + far * d, base + far * (d + n), base - far * (d - n)])


def piece_holding_camera(shape: BaseGeometry) -> Polygon | None:
    """The polygon of `shape` (a polygon or a collection) that holds the camera, if any."""
    held = [p for p in getattr(shape, "geoms", [shape]) if isinstance(p, Polygon) and p.contains(Point(0.0, 0.0))]
    return held[0] if held else None


def _width(side: Polygon, d: np.ndarray, n: np.ndarray, far: float) -> float:
    """Extent along d (metres) of the part of `side` between WIDTH_BAND metres from the
    camera on its n side (d, n: (2,) orthogonal unit vectors)."""
    lo, hi = WIDTH_BAND
    band = Polygon([lo * n - far * d, lo * n + far * d, hi * n + far * d, hi * n - far * d])
    part = side.intersection(band)
    if part.is_empty:
        return 0.0
    t = np.asarray([c for g in getattr(part, "geoms", [part]) for c in getattr(g, "exterior", g).coords]) @ d
    return float(t.max() - t.min())


def doorway_room(polygon: np.ndarray, edges: np.ndarray, camera_height: float) -> np.ndarray | None:
    """The small room a camera standing in a doorway looks into (module docstring), as
    an (M, 2) counter-clockwise world x-y floor polygon (metres, camera at the origin),
    or None when `edges` (`near_edges` longitudes) show no doorway or no side of the
    opening is a small room. polygon: (N, 2) the fitted floor, metres."""
    corners = np.asarray(polygon, np.float64)
    room = Polygon(corners).buffer(0)
    if room.is_empty or len(edges) < 2:
        return None
    far = 2.0 * float(np.abs(corners).max()) + 1.0  # the half-planes hold the whole room
    best: Polygon | None = None
    for lon_a, lon_b in itertools.combinations(np.asarray(edges, np.float64), 2):
        if abs(wrap_lon(lon_a - lon_b)) < math.radians(MIN_JAMB_SEPARATION_DEG):
            continue
        d = _axis(lon_a, lon_b)
        n = np.array([-d[1], d[0]])
        front, back = (piece_holding_camera(room.intersection(_half_plane(d, sign * n, far))) for sign in (1.0, -1.0))
        if front is None or back is None:
            continue
        small, large, toward = (front, back, n) if front.area <= back.area else (back, front, -n)
        if small.area > min(MAX_SMALL_ROOM_H2 * camera_height**2, MAX_SMALL_SHARE * room.area):
            continue
        if _width(large, d, -toward, far) < MIN_WIDER * _width(small, d, toward, far):
            continue
        if best is None or small.area < best.area:
            best = small
    if best is None:
        return None
    opened = piece_holding_camera(best.buffer(-SLIVER, join_style="mitre").buffer(SLIVER, join_style="mitre"))
    return np.asarray(orient(opened or best, 1.0).exterior.coords, np.float64)[:-1]
