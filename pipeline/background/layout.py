"""Room layout from one panorama (CPU, no learned weights): camera height, ceiling
height and floor polygon, as a `pipeline.scene.Layout` in the world frame.

Three ways, the `background.layout` backends:

- `estimate_layout` (estimate): floor-wall and ceiling-wall boundaries traced in the
  image (`boundaries`), walls and polygon fitted to them (`walls`). The image fixes
  the room's shape and its ceiling-to-camera ratio but not its size: the metric scale
  comes from the camera height when one is given, else from a depth map (the floor's
  distance below the camera), else from priors on camera and ceiling heights combined
  with the measured ratio.
- `layout_from_depth` (given): the same wall fit on boundaries read off a ray-length
  depth map: floor and ceiling planes from the depth's lowest and highest surfaces,
  per column the farthest wall-height point.
- `box_layout` (box): an axis-aligned box around the camera and the objects, the
  fallback when neither works.

Masks (H, 2H) bool of the objects: their pixels carry no wall evidence.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from shapely.geometry import Polygon
from shapely.geometry.polygon import orient

from pipeline.background.boundaries import Boundaries, detect_boundaries
from pipeline.background.doorway import near_edges, piece_holding_camera
from pipeline.background.walls import MIN_AREA, Observation, fit_floor_polygon
from pipeline.errors import Pano3DError
from pipeline.geometry.equirect import pixel_grid_lonlat
from pipeline.scene import Layout

#: Working panorama height of the boundary tracing.
WORKING_HEIGHT = 256
#: Priors (mean, standard deviation), metres, for the scale when nothing measures it:
#: a tripod or hand-held capture, and a residential ceiling.
CAMERA_HEIGHT_PRIOR = (1.6, 0.15)
CEILING_HEIGHT_PRIOR = (2.7, 0.3)
#: Mask dilation, as a share of the panorama height (object edges bleed into the wall).
MASK_DILATION = 0.006

#: Two boundary hypotheses whose wall fits' misfits are within this factor explain the
#: image about as well; when their rooms overlap by less than CONSENSUS_IOU, only the
#: floor both agree on is kept (`consensus_polygon`).
CONSENSUS_MISFIT = 1.25
CONSENSUS_IOU = 0.5
#: The intersection's outline is simplified to this tolerance (units of the camera height).
CONSENSUS_SIMPLIFY = 0.01

#: Depth layouts: floor and ceiling are sampled beyond this latitude (degrees); wall
#: points keep this far (metres) from both.
LAYOUT_CAP_DEG = 55.0
WALL_CLEARANCE = 0.1
#: Box fallback: the walls' least distance from the camera, and their margin around objects (metres).
BOX_CLEARANCE = 1.0
BOX_MARGIN = 0.3


def mask_union(masks: list[np.ndarray], shape: tuple[int, int]) -> np.ndarray:
    """(H, W) bool union of the (H, W) bool object masks."""
    union = np.zeros(shape, bool)
    for m in masks:
        m = np.asarray(m, bool)
        if m.shape != shape:
            raise Pano3DError(
                f"mask of shape {m.shape} does not match the panorama's {shape}; masks must have the panorama's size"
            )
        union |= m
    return union


def occlusion_mask(masks: list[np.ndarray], shape: tuple[int, int], dilation: float = MASK_DILATION) -> np.ndarray:
    """(H, W) bool union of the (H, W) bool object masks, dilated by `dilation` x H pixels
    (wrapping across the seam)."""
    union = mask_union(masks, shape)
    r = max(1, int(round(dilation * shape[0])))
    if not union.any():
        return union
    pad = np.concatenate([union[:, -r:], union, union[:, :r]], axis=1).astype(np.uint8)
    grown = cv2.dilate(pad, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))
    return grown[:, r:-r] > 0


def _resize(image: np.ndarray, height: int) -> np.ndarray:
    if image.shape[0] == height:
        return image
    interpolation = cv2.INTER_AREA if image.shape[0] > height else cv2.INTER_LINEAR
    return cv2.resize(image, (2 * height, height), interpolation=interpolation)


def _observations(b: Boundaries) -> list[Observation]:
    return [Observation(-1.0, b.floor_lat, b.floor_weight), Observation(b.ratio, b.ceiling_lat, b.ceiling_weight)]


def _header(b: Boundaries) -> Observation | None:
    """The ceiling boundary traced on its own, for `walls.follow_ceiling`, when traced."""
    if b.free_ceiling_lat is None or b.free_ceiling_weight is None:
        return None
    return Observation(b.ratio, b.free_ceiling_lat, b.free_ceiling_weight)


def wall_evidence(b: Boundaries) -> list[Observation]:
    """The floor boundary and, when traced, the ceiling traced on its own: two readings
    of the walls that can disagree (the joint trace's ceiling is tied to the floor by
    the ratio and repeats it). Through a wide opening the floor runs into the next
    room while the ceiling stops at the wall above it; cabinets hide the floor-wall
    line but not, when they reach it, the ceiling's. For fits that pool the points
    (`robust.rectangle_layout`); without a free ceiling, `_observations`."""
    header = _header(b)
    if header is None:
        return _observations(b)
    return [_observations(b)[0], header]


def camera_height_from_depth(depth: np.ndarray, floor_lat: np.ndarray, occluded: np.ndarray) -> float | None:
    """Camera height (metres) from a (H, 2H) ray-length depth map: the median depth of
    the pixels below the floor boundary (floor_lat, (W',) radians per column of any
    width), visible and with a valid depth, times -sin(lat). None with too few pixels."""
    H, W = depth.shape
    _, lat = pixel_grid_lonlat(H)
    cols = np.clip((np.arange(W) * len(floor_lat)) // W, 0, len(floor_lat) - 1)
    # Two degrees below the boundary: clear of the wall even where it is slightly off.
    below = lat[:, None] < floor_lat[cols][None, :] - math.radians(2.0)
    ok = below & ~occluded & np.isfinite(depth) & (depth > 0)
    if ok.sum() < 0.001 * H * W:
        return None
    z = depth * np.sin(lat)[:, None]
    return float(np.median(-z[ok]))


def camera_height_from_priors(ratio: float) -> float:
    """MAP camera height h given the measured ratio (ceiling z) / h = ratio, with Gaussian
    priors on h and on the ceiling height (1 + ratio) h (CAMERA_HEIGHT_PRIOR,
    CEILING_HEIGHT_PRIOR)."""
    (mh, sh), (mc, sc) = CAMERA_HEIGHT_PRIOR, CEILING_HEIGHT_PRIOR
    k = 1.0 + ratio
    return (mh / sh**2 + k * mc / sc**2) / (1.0 / sh**2 + k * k / sc**2)


def camera_height_sigma_from_priors(ratio: float | None) -> float:
    """Posterior sigma (metres) of `camera_height_from_priors` given the ratio; the
    camera-height prior's own without one (no ceiling measured)."""
    (_, sh), (_, sc) = CAMERA_HEIGHT_PRIOR, CEILING_HEIGHT_PRIOR
    if ratio is None:
        return sh
    k = 1.0 + ratio
    return 1.0 / math.sqrt(1.0 / sh**2 + k * k / sc**2)


@dataclass(frozen=True)
class Traced:
    """The boundary hypotheses of a panorama at the working height: column longitudes
    (W,), the hypotheses (`boundaries.detect_boundaries`), the full-resolution (H, 2H)
    bool occlusion mask of the objects and the longitudes (K,) of the vertical edges
    near the camera (`doorway.near_edges`)."""

    lon: np.ndarray
    hypotheses: tuple[Boundaries, ...]
    occluded: np.ndarray
    near_edges: np.ndarray

    @property
    def pixel(self) -> float:
        """Angular size of a working pixel, radians."""
        return 2.0 * math.pi / len(self.lon)


def trace_boundaries(pano_rgb: np.ndarray, masks: list[np.ndarray], working_height: int = WORKING_HEIGHT) -> Traced:
    """Floor-wall and ceiling-wall boundary hypotheses of an (H, 2H, 3) uint8 panorama
    with (H, 2H) bool object masks (their pixels carry no evidence)."""
    rgb = np.asarray(pano_rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[1] != 2 * rgb.shape[0]:
        raise Pano3DError(f"panorama must be (H, 2H, 3), got shape {rgb.shape}")
    occluded = occlusion_mask(masks, rgb.shape[:2])
    h = min(working_height, rgb.shape[0])
    small_occluded = _resize(occluded.astype(np.uint8), h) > 0
    lon, _ = pixel_grid_lonlat(h)
    small = _resize(rgb, h)
    return Traced(lon, tuple(detect_boundaries(small, small_occluded)), occluded, near_edges(small, ~small_occluded))


def scale_of(
    b: Boundaries, occluded: np.ndarray, camera_height: float | None, depth: np.ndarray | None
) -> tuple[float, str]:
    """(camera height in metres, source) for a layout traced as `b`: the given height
    ("estimate"), else measured from the depth's floor ("estimate+depth"), else the
    priors combined with the measured ratio ("estimate+priors")."""
    if camera_height is not None:
        return float(camera_height), "estimate"
    if depth is not None:
        measured = camera_height_from_depth(np.asarray(depth, np.float64), b.floor_lat, occluded)
        if measured is not None:
            return measured, "estimate+depth"
    return camera_height_from_priors(b.ratio), "estimate+priors"


def estimate_layout(
    pano_rgb: np.ndarray,
    masks: list[np.ndarray],
    camera_height: float | None = None,
    *,
    depth: np.ndarray | None = None,
    manhattan: bool = True,
    working_height: int = WORKING_HEIGHT,
    traced: Traced | None = None,
) -> Layout:
    """The room layout of an (H, 2H, 3) uint8 panorama (see the module docstring).

    masks: (H, 2H) bool object masks (their pixels are ignored). camera_height: metres,
    when known; otherwise from `depth` ((H, 2H) ray length, metres, NaN unknown) when
    given, else from priors. manhattan: walls at right angles (default) or any polygon.
    traced: the panorama's `trace_boundaries`, when already computed.
    Pure function of its arguments: the alignment stage may call it before the
    background stage runs, and the background stage reuses a layout it finds in the
    pipeline state. Raises Pano3DError when no room can be fitted.
    """
    traced = traced or trace_boundaries(pano_rgb, masks, working_height)
    # The boundary hypothesis whose walls fit it best (boundaries.detect_boundaries).
    fits, failures = [], []
    for b in traced.hypotheses:
        try:
            fits.append((fit_floor_polygon(traced.lon, _observations(b), traced.pixel, manhattan, _header(b)), b))
        except Pano3DError as exc:
            failures.append(exc)
    if not fits:
        raise failures[-1]
    fits.sort(key=lambda f: f[0].misfit)
    fit, b = fits[0]
    polygon = consensus_polygon([f.polygon for f, _ in fits], [f.misfit for f, _ in fits])
    camera_height, source = scale_of(b, traced.occluded, camera_height, depth)
    return Layout(
        camera_height=float(camera_height),
        ceiling_height=float(camera_height * (1.0 + b.ratio)),
        polygon=polygon * camera_height,
        source=source,
    )


def consensus_polygon(polygons: list[np.ndarray], misfits: list[float]) -> np.ndarray:
    """The floor polygon to keep from the fits of the boundary hypotheses, (N, 2) each
    (camera at the origin), sorted by misfit: the best fit, unless a rival explains the
    image about as well (misfit within CONSENSUS_MISFIT of it) and the two disagree on
    the room (IoU below CONSENSUS_IOU). Then the floor both agree on, their intersection,
    is kept: a wall that only one trace found (a far room seen through an opening, a
    boundary run across a blank wall) is not confirmed by the image, and an unconfirmed
    wall mostly adds floor the room does not have. The intersection's piece holding
    the camera is used, when it is a plausible room (MIN_AREA); else the best fit."""
    best = polygons[0]
    if len(polygons) < 2 or misfits[1] > CONSENSUS_MISFIT * max(misfits[0], 1e-9):
        return best
    a, b = Polygon(best).buffer(0), Polygon(polygons[1]).buffer(0)
    union = a.union(b).area
    if union <= 0 or a.intersection(b).area / union >= CONSENSUS_IOU:
        return best
    held = piece_holding_camera(a.intersection(b))
    if held is None or held.area < MIN_AREA:
        return best
    ring = np.asarray(orient(held.simplify(CONSENSUS_SIMPLIFY), 1.0).exterior.coords)[:-1]
    return ring.astype(np.float64)


def layout_from_depth(
    depth: np.ndarray, masks: list[np.ndarray], *, manhattan: bool = True, working_height: int = WORKING_HEIGHT
) -> Layout:
    """The room layout read off an (H, 2H) ray-length depth map (metres, NaN unknown):
    the floor and ceiling are the median heights of the visible depth near the nadir
    and the zenith (LAYOUT_CAP_DEG), and in every column the farthest visible point
    between them (objects masked out) is the wall; the same wall fit as the image
    path then gives the polygon. Raises Pano3DError when the depth shows no floor or
    ceiling."""
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2 or depth.shape[1] != 2 * depth.shape[0]:
        raise Pano3DError(f"depth must be (H, 2H) ray length in metres, got shape {depth.shape}")
    occluded = occlusion_mask(masks, depth.shape)
    h = min(working_height, depth.shape[0])
    # Nearest-neighbour resampling: averaging depths across an occluding edge would
    # invent surfaces in between.
    small = cv2.resize(depth, (2 * h, h), interpolation=cv2.INTER_NEAREST) if depth.shape[0] != h else depth
    hidden = _resize(occluded.astype(np.uint8), h) > 0
    lon, lat = pixel_grid_lonlat(h)
    valid = np.isfinite(small) & (small > 0) & ~hidden
    z = small * np.sin(lat)[:, None]
    horizontal = small * np.cos(lat)[:, None]
    cap = math.radians(LAYOUT_CAP_DEG)
    floor_px = valid & (lat[:, None] < -cap)
    ceiling_px = valid & (lat[:, None] > cap)
    if floor_px.sum() < 16 or ceiling_px.sum() < 16:
        raise Pano3DError(
            "the depth map shows too little floor or ceiling to fit a room; use background.layout=estimate or box"
        )
    floor_z, ceiling_z = float(np.median(z[floor_px])), float(np.median(z[ceiling_px]))
    if not floor_z < 0 < ceiling_z:
        raise Pano3DError(
            f"depth gives a floor at z = {floor_z:.2f} m and a ceiling at {ceiling_z:.2f} m; the "
            "camera must be between them (is the depth ray length in metres?)"
        )
    on_wall = valid & (z > floor_z + WALL_CLEARANCE) & (z < ceiling_z - WALL_CLEARANCE)
    r = np.where(on_wall, horizontal, -np.inf).max(axis=0)
    seen = on_wall.sum(axis=0) >= 3
    h_cam = -floor_z
    with np.errstate(divide="ignore", invalid="ignore"):
        weight = np.where(seen & np.isfinite(r) & (r > 0), 1.0, 0.0)
        r_h = np.where(weight > 0, r / h_cam, 1.0)
    ratio = ceiling_z / h_cam
    observations = [
        Observation(-1.0, np.arctan2(-1.0, r_h), weight),
        Observation(ratio, np.arctan2(ratio, r_h), weight),
    ]
    polygon = fit_floor_polygon(lon, observations, math.pi / h, manhattan).polygon
    return Layout(camera_height=h_cam, ceiling_height=ceiling_z - floor_z, polygon=polygon * h_cam, source="given")


def box_layout(footprints: list[np.ndarray], camera_height: float, ceiling_height: float | None = None) -> Layout:
    """The fallback room: the axis-aligned box around the camera (at least BOX_CLEARANCE
    from it) and the objects' (K, 2) world x-y footprints, BOX_MARGIN beyond them;
    ceiling_height defaults to CEILING_HEIGHT_PRIOR's mean (raised above the camera
    when needed)."""
    lo = np.full(2, -BOX_CLEARANCE)
    hi = np.full(2, BOX_CLEARANCE)
    for f in footprints:
        f = np.asarray(f, dtype=np.float64).reshape(-1, 2)
        lo = np.minimum(lo, f.min(axis=0) - BOX_MARGIN)
        hi = np.maximum(hi, f.max(axis=0) + BOX_MARGIN)
    polygon = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
    ceiling = max(ceiling_height or CEILING_HEIGHT_PRIOR[0], camera_height + 0.5)
    return Layout(camera_height=float(camera_height), ceiling_height=float(ceiling), polygon=polygon, source="box")
