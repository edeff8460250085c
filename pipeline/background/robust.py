"""The room layout the product uses: the estimate, checked, with fallbacks.

A layout must not be absurd (issue 18): `check_layout` says why one is, and
`room_layout` then falls back, at the same camera height:

1. `estimate`: `layout.estimate_layout` (walls fitted to the traced boundaries), and
   when general polygons were asked for, the Manhattan fit of the same boundaries.
2. `rectangle`: a Manhattan-constrained rectangle from the floor boundary and the
   ceiling traced on its own (`layout.wall_evidence`; each of the four walls at the
   weighted median distance of the boundary points facing it, along the room's
   dominant yaw), grown to hold the camera and the objects.
3. `box`: `layout.box_layout`, the axis-aligned box around the camera and the objects.

An estimate that passes is cut down to the small room the camera looks into when it
stands in a doorway (`doorway.doorway_room`: a closet photographed from its opening),
unless that small room fails the checks; a warning says so.

The checks, each a reason a layout is rejected: the polygon is simple and holds the
camera; its area and reach are plausible for the camera height (a room is at least
MIN_AREA_H2 h^2 and no corner is more than MAX_REACH_H h from the camera); the ceiling
is above the camera and not absurdly high; every object's floor contact (world x-y
points, when given) lies inside it, within CONTACT_MARGIN.

Every fallback says so: `Layout.source` names it ("rectangle+priors", "box", ...) and
`RoomLayout.warnings` says what was wrong with the estimate.

`background.layout=horizon` puts HorizonNet's layout (`pipeline.backends.HORIZON_LAYOUT`,
reached through the registry) in front of that chain: `horizon_room_layout` checks it the
same way and, when it is rejected, runs `room_layout`, with a warning saying why.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
from shapely import contains_xy
from shapely.geometry import Point, Polygon

from pipeline import registry
from pipeline.backends import HORIZON_LAYOUT
from pipeline.background.doorway import doorway_room
from pipeline.background.layout import (
    WORKING_HEIGHT,
    Traced,
    box_layout,
    estimate_layout,
    scale_of,
    trace_boundaries,
    wall_evidence,
)
from pipeline.background.walls import MIN_AREA, _local_lines, _points, dominant_yaw
from pipeline.errors import Pano3DError
from pipeline.scene import Layout

#: Plausible room for a camera h above the floor: floor area at least MIN_AREA_H2 h^2
#: (the wall fit's own limit), no corner farther than MAX_REACH_H h (16 m at 1.6 m),
#: a ceiling between MIN_HEADROOM metres above the camera and MAX_CEILING_H h above the floor.
MIN_AREA_H2 = MIN_AREA
MAX_REACH_H = 10.0
MIN_HEADROOM = 0.2
MAX_CEILING_H = 4.0
#: Object floor contacts may stand this far (metres) outside the walls (mask bleed,
#: a wall's estimate a little short).
CONTACT_MARGIN = 0.3
#: Rectangle fallback: walls at least this far from the camera and this far beyond the
#: objects' contacts (metres).
RECT_CLEARANCE = 0.5
RECT_MARGIN = 0.3


@dataclass(frozen=True)
class RoomLayout:
    """A layout and the warnings about it."""

    layout: Layout
    warnings: list[str] = field(default_factory=list)


def check_layout(layout: Layout, contacts: np.ndarray | None = None) -> str | None:
    """Why `layout` is absurd (module docstring), or None when it passes every check.
    contacts: (K, 2) world x-y floor contacts of the objects, metres."""
    h = float(layout.camera_height)
    if layout.polygon is None or len(layout.polygon) < 3:
        return "it has no floor polygon"
    poly = np.asarray(layout.polygon, np.float64)
    shape = Polygon(poly)
    if not shape.is_valid:
        return "its walls cross each other"
    if not shape.contains(Point(0.0, 0.0)):
        return "it does not contain the camera"
    if shape.area < MIN_AREA_H2 * h * h:
        return f"its floor ({shape.area:.1f} m^2) is implausibly small for a camera {h:.2f} m high"
    reach = float(np.linalg.norm(poly, axis=1).max())
    if reach > MAX_REACH_H * h:
        return f"a corner is {reach:.1f} m from the camera, implausibly far for a camera {h:.2f} m high"
    ceiling = layout.ceiling_height
    if ceiling is None or not h + MIN_HEADROOM <= ceiling <= MAX_CEILING_H * h:
        return f"its ceiling ({ceiling} m above the floor) is implausible for a camera {h:.2f} m high"
    if contacts is not None and len(contacts):
        xy = np.asarray(contacts, np.float64).reshape(-1, 2)
        outside = ~contains_xy(shape.buffer(CONTACT_MARGIN), xy[:, 0], xy[:, 1])
        if outside.any():
            return f"{int(outside.sum())} of the objects' {len(xy)} floor contacts lie outside its walls"
    return None


def rectangle_layout(
    lon: np.ndarray,
    observations: list,
    camera_height: float,
    ratio: float,
    pixel: float,
    contacts: np.ndarray | None = None,
) -> Layout:
    """The Manhattan rectangle fallback (module docstring) from per-column boundary
    `observations` (`walls.Observation`, units of h) over column longitudes lon (W,);
    metres at `camera_height`, ceiling at (1 + ratio) h. Raises Pano3DError without
    boundary evidence."""
    points, weights, _ = _points(lon, observations)
    phi, _, quality = _local_lines(points, weights, pixel)
    if quality.sum() <= 0 and weights.sum() <= 0:
        raise Pano3DError("no floor or ceiling boundary was found for a rectangular room")
    yaw = dominant_yaw(phi, quality) if quality.sum() > 0 else 0.0
    pts, wts = points.reshape(-1, 2) * camera_height, weights.reshape(-1)
    dirs = np.arctan2(pts[:, 1], pts[:, 0])
    xy = np.zeros((0, 2)) if contacts is None else np.asarray(contacts, np.float64).reshape(-1, 2)
    offsets = []
    for k in range(4):
        angle = yaw + 0.5 * math.pi * k
        n = np.array([math.cos(angle), math.sin(angle)])
        facing = (wts > 0) & (np.cos(dirs - angle) > math.cos(math.pi / 4))
        c = RECT_CLEARANCE
        if facing.any():
            c = max(c, _weighted_median(pts[facing] @ n, wts[facing]))
        if len(xy):
            c = max(c, float((xy @ n).max()) + RECT_MARGIN)
        offsets.append(c)
    corners = []
    for k in range(4):
        a, b = yaw + 0.5 * math.pi * k, yaw + 0.5 * math.pi * (k + 1)
        M = np.array([[math.cos(a), math.sin(a)], [math.cos(b), math.sin(b)]])
        corners.append(np.linalg.solve(M, np.array([offsets[k], offsets[(k + 1) % 4]])))
    return Layout(
        camera_height=float(camera_height),
        ceiling_height=float(camera_height * (1.0 + ratio)),
        polygon=np.array(corners),
        source="rectangle",
    )


def _small_room(layout: Layout, traced: Traced, contacts: np.ndarray | None) -> Layout | None:
    """The small room of `doorway.doorway_room` when the camera stands in a doorway and
    that room passes `check_layout` (the objects' contacts inside it), else None."""
    polygon = None if layout.polygon is None else doorway_room(layout.polygon, traced.near_edges, layout.camera_height)
    if polygon is None:
        return None
    small = replace(layout, polygon=polygon)
    return small if check_layout(small, contacts) is None else None


def _weighted_median(x: np.ndarray, w: np.ndarray) -> float:
    order = np.argsort(x)
    cw = np.cumsum(w[order])
    return float(x[order][np.searchsorted(cw, 0.5 * cw[-1])])


def room_layout(
    pano_rgb: np.ndarray,
    masks: list[np.ndarray],
    camera_height: float | None = None,
    *,
    depth: np.ndarray | None = None,
    manhattan: bool = True,
    working_height: int = WORKING_HEIGHT,
    contacts: np.ndarray | None = None,
    footprints: list[np.ndarray] | None = None,
    default_camera_height: float = 1.6,
    doorway: bool = True,
) -> RoomLayout:
    """The checked layout of an (H, 2H, 3) uint8 panorama (module docstring).

    masks: (H, 2H) bool object masks. camera_height: metres when known (every fallback
    keeps it); else measured from `depth` or from priors as `estimate_layout` does.
    contacts: (K, 2) world x-y floor contacts of the objects; footprints: their (M, 2)
    footprint corners, for the box. default_camera_height: the box's when nothing
    measured one. doorway: cut the estimate down to the small room a camera standing in
    a doorway looks into (`doorway.doorway_room`). Raises only for a panorama of the
    wrong shape: the box always stands.
    """
    traced = trace_boundaries(pano_rgb, masks, working_height)
    warnings: list[str] = []
    reasons: list[str] = []
    height, scale_source = camera_height, "estimate"
    for manhattan_fit in [manhattan] if manhattan else [False, True]:
        try:
            layout = estimate_layout(
                pano_rgb, masks, camera_height, depth=depth, manhattan=manhattan_fit, traced=traced
            )
        except Pano3DError as exc:
            reasons.append(str(exc))
            continue
        height, scale_source = layout.camera_height, layout.source
        why = check_layout(layout, contacts)
        if why is None:
            if reasons:
                warnings.append(f"room layout: the general fit failed ({reasons[-1]}); using the Manhattan fit")
            small = _small_room(layout, traced, contacts) if doorway else None
            if small is not None:
                warnings.append(
                    f"room layout: the camera stands in an opening between two spaces (vertical edges close to it on "
                    f"both sides); the room is taken as the small one it looks into ({Polygon(small.polygon).area:.1f} "
                    f"m^2 of the {Polygon(layout.polygon).area:.1f} m^2 seen), closed across the opening; to keep "
                    "both, give objects standing in the larger space or set background.doorway=false"
                )
                return RoomLayout(small, warnings)
            return RoomLayout(layout, warnings)
        reasons.append(f"the estimated room is implausible: {why}")
    b = traced.hypotheses[-1]
    try:
        # The estimate's scale when it gave one (and its source says how it was found).
        rect_height, scale = (height, scale_source) if height is not None else scale_of(b, traced.occluded, None, depth)
        rect = rectangle_layout(traced.lon, wall_evidence(b), rect_height, b.ratio, traced.pixel, contacts)
        rect.source += scale.removeprefix("estimate")
        why = check_layout(rect, contacts)
        if why is None:
            warnings.append(
                f"room layout: {reasons[-1]}; using a rectangle fitted to the floor and ceiling boundaries instead "
                f"(layout.source {rect.source})"
            )
            return RoomLayout(rect, warnings)
        reasons.append(f"the rectangle fitted to the boundaries is implausible: {why}")
    except Pano3DError as exc:
        reasons.append(str(exc))
    # The box: the camera height fixed so far (given, or the estimate's), else the default.
    height = float(height if height is not None else default_camera_height)
    box = box_layout(
        list(footprints or []) + ([np.asarray(contacts)] if contacts is not None and len(contacts) else []), height
    )
    why = reasons[-1] if reasons else "no boundaries"
    warnings.append(
        f"room layout estimation failed ({why}); using a box around the camera and the objects "
        "instead (layout.source box)"
    )
    return RoomLayout(box, warnings)


def horizon_room_layout(
    pano_rgb: np.ndarray,
    masks: list[np.ndarray],
    camera_height: float | None = None,
    *,
    on: object = "cpu",
    depth: np.ndarray | None = None,
    manhattan: bool = True,
    working_height: int = WORKING_HEIGHT,
    contacts: np.ndarray | None = None,
    footprints: list[np.ndarray] | None = None,
    default_camera_height: float = 1.6,
    doorway: bool = True,
) -> RoomLayout:
    """HorizonNet's layout of the panorama (its model on torch device `on`), checked as
    `room_layout` checks the estimate; when rejected, `room_layout` with the same
    arguments, and a warning naming why and the layout used instead. Raises what the
    model's loader raises (a checkpoint that does not load: the run asked for it)."""
    horizon_layout = registry.import_attr(HORIZON_LAYOUT)
    learned = horizon_layout(pano_rgb, masks, camera_height, depth=depth, manhattan=manhattan, on=on)
    why = learned if isinstance(learned, str) else check_layout(learned, contacts)
    if why is None:
        return RoomLayout(learned)
    found = room_layout(
        pano_rgb,
        masks,
        camera_height,
        depth=depth,
        manhattan=manhattan,
        working_height=working_height,
        contacts=contacts,
        footprints=footprints,
        default_camera_height=default_camera_height,
        doorway=doorway,
    )
    warning = (
        f"room layout: HorizonNet's room was rejected ({why}); using the classical estimate instead "
        f"(layout.source {found.layout.source})"
    )
    return RoomLayout(found.layout, [warning, *found.warnings])


def layout_finder(layout: str, device: object = "cpu") -> Callable[..., RoomLayout]:
    """The checked-layout function of `background.layout` for the estimating values:
    `horizon_room_layout` on torch device `device` for "horizon", else `room_layout`."""
    return functools.partial(horizon_room_layout, on=device) if layout == "horizon" else room_layout
