"""The floor prior: metric constraints on objects from their masks alone (no depth).

A camera at height h above a flat floor sees a floor point in direction (lon, lat),
lat < 0, at horizontal distance h / tan(-lat). An object standing on the floor meets
it along its lowest visible pixels, so those pixels put metric points under the
object (its contacts). Per instance, on the H x 2H panorama:

1. The lowest pixel of every column of its mask, and what lies just below it: the
   floor (a contact), another instance (the contact is hidden by a nearer object, or
   the object rests on it), the panorama's bottom edge, or - above the horizon -
   nothing the floor can explain.
2. Contacts between legs are dropped: there the lowest pixel is the table top's edge,
   whose floor point lies behind the table (`lower_envelope`); so are contacts too far
   from the nearest one to lie under the object's typical footprint (`under_object`:
   floor seen below an overhang at its side).
3. The kind: "floor" (enough contacts, at a distance the size prior does not rule
   out), "support" (resting on the instance below it: its bottom at that object's
   typical height, contacts on that plane), "hidden-floor" (on the floor behind a
   nearer object: distance from the size prior, beyond the occluder), "free"
   (wall-mounted or hanging, or nothing below it: the size prior and the mask's
   angular size, or the room layout's wall when one is known and agrees). A label
   that stands on the floor (catalogue placement floor or against-wall) is never
   "free": without a contact its bottom is hidden ("hidden-floor").
4. A sparse pseudo point cloud: every few mask pixels lifted onto a vertical surface
   through their column's contact (the front of a box-like object).

Labels bring the catalogue's placement kind and typical size (`size_priors`). All
points are world metres (Z up, camera at the origin), shape (N, 3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipeline.geometry.equirect import pixel_grid_lonlat

#: Fewest kept contacts for a floor contact to count.
MIN_CONTACTS = 3
#: Lower envelope: rows within this share of the mask's height count as level.
ENVELOPE_TOL = 0.04
#: Pseudo point cloud size (points taken evenly from the mask's pixels).
MAX_POINTS = 800
#: Placement kinds of the catalogue that never touch the floor, and those that always do.
OFF_FLOOR = ("wall-mounted", "ceiling")
ON_FLOOR = ("floor", "against-wall")
#: Nearest plausible distance of an object from the camera (m).
MIN_DISTANCE = 0.3
#: An object hidden behind another is at least this far behind the occluder's front (m).
BEHIND = 0.1
#: Floor contacts are trusted unless they put the object this many times farther than
#: its typical size does (seen diagonally, a footprint looks up to 1.41 x its side).
FLOOR_AGREEMENT = 2.0
#: A wall distance is trusted when within this factor of the size prior's distance.
WALL_AGREEMENT = 1.5
#: A layout agrees with the objects when this share of their floor contacts lies in
#: its polygon grown by LAYOUT_MARGIN metres.
LAYOUT_AGREEMENT = 0.8
LAYOUT_MARGIN = 0.3


@dataclass(frozen=True)
class ObjectPrior:
    """The floor prior's knowledge of one object, world frame.

    kind: "floor", "support", "hidden-floor" or "free" (module docstring).
    distance: horizontal distance (m) of its nearest bottom point, or of the object
    when only the size prior places it; None when nothing is known.
    bottom_z: world z of its bottom (the floor, or its support's top), or None.
    contacts (K, 3): points under its lowest visible pixels on the bottom plane.
    points (N, 3): the pseudo point cloud. support: the instance it rests on, if any.
    reason: the evidence, in words.
    """

    kind: str
    distance: float | None
    bottom_z: float | None
    contacts: np.ndarray
    points: np.ndarray
    support: str | None = None
    reason: str = ""


def unwrap_columns(cols: np.ndarray, width: int) -> np.ndarray:
    """Columns (K,) of a mask as a contiguous run: shifted across the seam (values may
    exceed width or go negative) so that the largest empty gap lies outside them."""
    occupied = np.unique(cols)
    if len(occupied) < 2:
        return cols.astype(np.int64)
    gaps = np.diff(np.r_[occupied, occupied[0] + width])
    start = occupied[(int(np.argmax(gaps)) + 1) % len(occupied)]
    return ((cols - start) % width + start).astype(np.int64)


def lowest_pixels(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Columns (K,) with mask pixels and the row (K,) of each one's lowest pixel."""
    H = mask.shape[0]
    cols = np.flatnonzero(mask.any(axis=0))
    rows = H - 1 - np.argmax(mask[::-1, cols], axis=0)
    return cols, rows


def lower_envelope(cols: np.ndarray, rows: np.ndarray, width: int) -> np.ndarray:
    """(K,) bool: the lowest pixels that are no gap between legs (module docstring, 2).

    A bottom edge seen from outside falls monotonically to its nearest point, so at
    any column it is lower on one side only; a column with clearly lower pixels on
    both sides (by more than ENVELOPE_TOL of the mask's height) is a gap.
    """
    u = unwrap_columns(cols, width)
    order = np.argsort(u)
    r = rows[order].astype(np.float64)
    tol = max(ENVELOPE_TOL * (r.max() - r.min() + 1), 1.0)
    left = np.maximum.accumulate(np.r_[-np.inf, r[:-1]])
    right = np.maximum.accumulate(np.r_[r[1:], -np.inf][::-1])[::-1]
    keep = np.zeros(len(u), bool)
    keep[order] = ~((left > r + tol) & (right > r + tol))
    return keep


def plane_points(cols: np.ndarray, v: np.ndarray, height: int, z: float) -> np.ndarray:
    """(K, 3) points where the rays through (column centre, continuous row v) meet the
    plane of height z (NaN rows where they do not go towards it)."""
    lon_c, _ = pixel_grid_lonlat(height)
    lon = lon_c[cols % (2 * height)]
    lat = math.pi * (0.5 - np.asarray(v, dtype=np.float64) / height)
    tan = np.tan(lat)
    with np.errstate(divide="ignore", invalid="ignore"):
        dist = np.where(tan * z > 1e-9, z / tan, np.nan)
    return np.stack([dist * np.sin(lon), dist * np.cos(lon), np.full_like(dist, z)], axis=1)


def billboard(mask: np.ndarray, cols: np.ndarray, distances: np.ndarray, max_points: int = MAX_POINTS) -> np.ndarray:
    """(N, 3) pseudo points: mask pixels lifted onto a vertical surface at horizontal
    distance distances[k] in column cols[k] (interpolated between given columns)."""
    H, W = mask.shape
    rows, pcols = np.nonzero(mask)
    if len(rows) == 0 or len(cols) == 0:
        return np.zeros((0, 3))
    pick = np.unique(np.linspace(0, len(rows) - 1, min(max_points, len(rows))).astype(np.int64))
    rows, pcols = rows[pick], pcols[pick]
    u_all = unwrap_columns(np.r_[cols, pcols], W)
    u_known, u_px = u_all[: len(cols)], u_all[len(cols) :]
    order = np.argsort(u_known)
    d = np.interp(u_px, u_known[order], np.asarray(distances, dtype=np.float64)[order])
    lon_c, lat_c = pixel_grid_lonlat(H)
    lon, lat = lon_c[pcols], lat_c[rows]
    return np.stack([d * np.sin(lon), d * np.cos(lon), d * np.tan(lat)], axis=1)


def angular_width(mask: np.ndarray) -> float:
    """Longitude span (radians) of a mask, seam-safe."""
    cols = np.flatnonzero(mask.any(axis=0))
    u = unwrap_columns(cols, mask.shape[1])
    return (u.max() - u.min() + 1) * 2.0 * math.pi / mask.shape[1]


def _horizontal(points: np.ndarray) -> np.ndarray:
    return np.hypot(points[:, 0], points[:, 1])


def _size_distance(mask: np.ndarray, size: np.ndarray | None) -> float | None:
    """Distance at which the typical footprint (largest horizontal side) spans the mask's longitude."""
    if size is None:
        return None
    return max(float(max(size[0], size[1])) / (2.0 * math.tan(min(angular_width(mask), 3.0) / 2.0)), MIN_DISTANCE)


def under_object(contacts: np.ndarray, size: np.ndarray | None) -> np.ndarray:
    """(K,) bool: the floor contacts (K, 3) within FLOOR_AGREEMENT x the typical
    footprint's diagonal (size (3,): w, d, h) of the nearest one. An object's contacts
    lie under its footprint; one farther out is floor seen past it, below an overhang at
    its side (a counter top, a table top past its legs), and a single one metres away
    would stretch the room's layout to hold it. All kept without a size."""
    if size is None or not len(contacts):
        return np.ones(len(contacts), bool)
    xy = contacts[:, :2]
    nearest = xy[int(np.argmin(_horizontal(contacts)))]
    return np.hypot(*(xy - nearest).T) <= FLOOR_AGREEMENT * math.hypot(float(size[0]), float(size[1]))


def _too_far(contacts: np.ndarray, mask: np.ndarray, size: np.ndarray | None) -> bool:
    """Whether floor contacts put the object so far that it would be over
    FLOOR_AGREEMENT times its typical size (its lowest pixels then see floor behind it:
    it hangs on a wall, or a non-instance hides its bottom)."""
    d_size = _size_distance(mask, size)
    return d_size is not None and float(_horizontal(contacts).min()) > FLOOR_AGREEMENT * d_size


def _hidden_distance(mask: np.ndarray, camera_height: float, size: np.ndarray | None) -> float | None:
    """Distance of a floor object with a hidden bottom: where its typical height meets the
    top of its mask, when that is well conditioned, else from its angular width."""
    if size is None:
        return None
    rows = np.flatnonzero(mask.any(axis=1))
    lat_top = math.pi * (0.5 - rows.min() / mask.shape[0])
    z_top = float(size[2]) - camera_height
    if abs(math.tan(lat_top)) > 0.05 and z_top * lat_top > 0:
        return max(z_top / math.tan(lat_top), MIN_DISTANCE)
    return _size_distance(mask, size)


def wall_distance(mask: np.ndarray, polygon: np.ndarray) -> float | None:
    """Horizontal distance to the room polygon's wall (N, 2) along the mask's mean longitude."""
    from shapely.geometry import LineString, Polygon

    cols = np.flatnonzero(mask.any(axis=0))
    lon_c, _ = pixel_grid_lonlat(mask.shape[0])
    lon = math.atan2(np.sin(lon_c[cols]).mean(), np.cos(lon_c[cols]).mean())
    ray = LineString([(0.0, 0.0), (100.0 * math.sin(lon), 100.0 * math.cos(lon))])
    hit = Polygon(polygon).exterior.intersection(ray)
    if hit.is_empty:
        return None
    return float(min(math.hypot(*p.coords[0]) for p in getattr(hit, "geoms", [hit])))


def layout_agrees(polygon: np.ndarray, priors: dict[str, ObjectPrior]) -> bool:
    """Whether a room polygon (N, 2) holds the floor contacts of the objects (a layout
    estimate that cuts through furniture standing on the floor is wrong there)."""
    from shapely import contains_xy
    from shapely.geometry import Polygon

    contacts = [p.contacts[:, :2] for p in priors.values() if p.kind == "floor" and len(p.contacts)]
    if not contacts:
        return True
    xy = np.concatenate(contacts)
    return float(np.mean(contains_xy(Polygon(polygon).buffer(LAYOUT_MARGIN), xy[:, 0], xy[:, 1]))) >= LAYOUT_AGREEMENT


def floor_prior(
    masks: dict[str, np.ndarray],
    camera_height: float,
    placements: dict[str, str | None],
    size_priors: dict[str, np.ndarray | None],
    wall_polygon: np.ndarray | None = None,
) -> dict[str, ObjectPrior]:
    """ObjectPrior of every instance (module docstring).

    masks: name -> (H, 2H) bool mask. placements: name -> the label's catalogue
    placement kind ("floor", "against-wall", "on-top-of", "wall-mounted", "ceiling") or
    None when unknown. size_priors: name -> typical (w, d, h) metres or None.
    wall_polygon: (N, 2) floor polygon of the room layout, when one was estimated.
    """
    if not masks:
        return {}
    H, W = next(iter(masks.values())).shape
    names = list(masks)
    ids = np.full((H, W), -1, np.int32)
    for k, name in enumerate(names):
        ids[masks[name]] = k
    floor_z = -float(camera_height)
    out: dict[str, ObjectPrior] = {}
    pending: list[tuple[str, str, str, str | None]] = []  # (name, kind, why, the other object)
    for k, name in enumerate(names):
        mask = masks[name]
        cols, rows = lowest_pixels(mask)
        at_edge = rows == H - 1
        below = np.where(at_edge, -1, ids[np.minimum(rows + 1, H - 1), cols])
        occluded = (below >= 0) & (below != k)
        lat_bottom = math.pi * (0.5 - (rows + 1) / H)
        free = ~occluded & ~at_edge & (lat_bottom < 0)
        placement = placements.get(name)
        keep = free & lower_envelope(cols, rows, W) if free.any() else free
        support_id = int(np.bincount(below[occluded]).argmax()) if occluded.any() else None
        if keep.sum() >= MIN_CONTACTS:
            keep[keep] = under_object(plane_points(cols[keep], rows[keep] + 1.0, H, floor_z), size_priors.get(name))
        contacts = plane_points(cols[keep], rows[keep] + 1.0, H, floor_z) if keep.sum() >= MIN_CONTACTS else None
        if placement in OFF_FLOOR:
            pending.append((name, "free", f"its label is {placement}", None))
        elif placement == "on-top-of" and support_id is not None:
            pending.append((name, "support", f"it rests on {names[support_id]}", names[support_id]))
        elif contacts is not None and not _too_far(contacts, mask, size_priors.get(name)):
            d = _horizontal(contacts)
            out[name] = ObjectPrior(
                "floor",
                float(d.min()),
                floor_z,
                contacts,
                billboard(mask, cols[keep], d),
                reason=f"{int(keep.sum())} floor contacts",
            )
        elif contacts is not None:
            far = (
                "below it is floor far behind it (the floor there would make it over "
                f"{FLOOR_AGREEMENT:g} x its typical size)"
            )
            if placement in ON_FLOOR:  # it cannot hang: something the masks miss hides its bottom
                pending.append((name, "hidden-floor", f"{far}; its label stands on the floor", None))
            else:
                pending.append((name, "free", f"{far}: it hangs or is hidden", None))
        elif occluded.any() or at_edge.any():
            why = (
                f"its floor contact is hidden by {names[support_id]}"
                if support_id is not None
                else "it runs off the bottom of the panorama"
            )
            pending.append((name, "hidden-floor", why, names[support_id] if support_id is not None else None))
        elif placement in ON_FLOOR:
            pending.append(
                (name, "hidden-floor", "no floor below its lowest pixels, but its label stands on the floor", None)
            )
        else:
            pending.append((name, "free", "no floor below its lowest pixels", None))
    # Second pass: what depends on other objects (occluders' distances, supports' heights).
    for name, kind, why, other in pending:
        mask, size = masks[name], size_priors.get(name)
        occluder = out.get(other) if other is not None else None
        if kind == "support":
            top = size_priors.get(other) if other is not None else None
            if top is None:
                kind, why = "free", f"{why}, whose height is unknown"
            else:
                bottom = floor_z + float(top[2])
                cols, rows = lowest_pixels(mask)
                contacts = plane_points(cols, rows + 1.0, H, bottom)
                good = np.isfinite(contacts).all(axis=1)
                if good.sum() >= MIN_CONTACTS:
                    d = _horizontal(contacts[good])
                    out[name] = ObjectPrior(
                        "support",
                        float(d.min()),
                        bottom,
                        contacts[good],
                        billboard(mask, cols[good], d),
                        support=other,
                        reason=f"{why}, top at its typical height",
                    )
                    continue
                kind, why = "free", f"{why}, but its top is at the camera's height"
        if kind == "hidden-floor":
            dist = _hidden_distance(mask, camera_height, size)
            if dist is not None and occluder is not None and occluder.distance is not None:
                dist = max(dist, occluder.distance + BEHIND)
            out[name] = _at_distance(mask, "hidden-floor", dist, floor_z, why)
            continue
        dist = _size_distance(mask, size)
        wall = wall_distance(mask, wall_polygon) if wall_polygon is not None and size is not None else None
        if wall is not None and size is not None:
            front = max(wall - float(min(size[0], size[1])), MIN_DISTANCE)  # a depth off the wall
            # The wall is the better measure, unless it and the size prior disagree: then
            # the layout is wrong here (a typical size is rarely off by half).
            if dist is None or 1.0 / WALL_AGREEMENT <= front / dist <= WALL_AGREEMENT:
                dist, why = front, f"{why}, on the layout's wall"
        out[name] = _at_distance(mask, "free", dist, None, why)
    return {name: out[name] for name in names}


def _at_distance(
    mask: np.ndarray, kind: str, distance: float | None, bottom_z: float | None, reason: str
) -> ObjectPrior:
    """A prior with no contacts: the pseudo cloud at one distance (none when unknown)."""
    if distance is None:
        return ObjectPrior(kind, None, bottom_z, np.zeros((0, 3)), np.zeros((0, 3)), reason=f"{reason}; no size prior")
    cols = np.flatnonzero(mask.any(axis=0))
    pts = billboard(mask, cols, np.full(len(cols), distance))
    return ObjectPrior(kind, float(distance), bottom_z, np.zeros((0, 3)), pts, reason=reason)
