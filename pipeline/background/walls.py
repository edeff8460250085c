"""Floor polygon from per-column boundary observations: wall lines, then a polygon.

Input: for every panorama column (longitude lon_u) one or more boundary observations,
each a horizontal plane at height z relative to the camera (the floor z = -h, the
ceiling z = ratio h) seen at latitude lat_u with a weight. A wall at horizontal
distance r along the column's direction meets that plane at tan(lat) = z / r.

1. Each observation gives a floor-plan point r (sin lon, cos lon); a short line fitted
   through the points of neighbouring columns gives each column a wall orientation.
2. Candidate walls are lines n . p = c (n the outward unit normal, c > 0): the peaks of
   the weighted histogram of (orientation, log c) of the local lines (and, in
   Manhattan rooms, of the single points projected on each orientation). Manhattan
   rooms restrict orientations to the dominant yaw plus multiples of 90 degrees;
   general rooms keep any orientation. Columns no candidate reaches get one more.
3. A dynamic programme over the columns (wrapping across the seam) gives every column
   one candidate wall, minimising the image-space misfit (in pixels, truncated, so
   clutter in front of a wall only costs a bounded amount) plus a cost per corner.
   Neighbouring walls meet at a corner where they intersect near the switch; else the
   switch is an occlusion, allowed only where the nearer wall can hide what lies
   behind its end (`_occlusion_ok`): the path then runs behind the nearer wall,
   perpendicular to it (the part of the room hidden from the camera).
4. Openings are closed (`close_openings`): a stretch of farther walls between two runs
   of the same wall, which lies in front of them, was seen through a gap in it. Where
   the floor boundary leaves a wall, for a farther one through a door or a nearer one
   along furniture standing against it, but the ceiling boundary traced on its own runs
   on along that wall (`follow_ceiling`), the wall runs on: the ceiling-wall line is
   rarely hidden, and a door has the wall above it.
5. The walls' corners in order of longitude form the polygon (turned counter-clockwise).

All distances scale with the camera height: the fit works in units of h and the
caller scales the polygon.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter
from shapely.geometry import Point, Polygon

from pipeline.errors import Pano3DError

#: Columns on either side in each column's local line fit.
LOCAL_HALF = 3
#: Histogram bins: log offset (offsets in units of h, walls within OFFSET_RANGE),
#: smoothed over OFFSET_SMOOTH bins, and for general rooms orientation (degrees).
LOG_OFFSET_BIN = 0.02
OFFSET_SMOOTH = 2.5
OFFSET_RANGE = (0.25, 15.0)
ANGLE_BIN_DEG = 2.0
#: The Manhattan yaw is refined on the normals within this many degrees of the mode.
YAW_WINDOW_DEG = 3.0
#: Local lines whose offset is below this share of their points' distance are ignored.
MIN_INCIDENCE_COS = 0.2
#: Weight of a single floor-plan point, relative to a local line, as a wall sample.
POINT_SHARE = 0.25
#: Candidate walls: at most this many (PEAKS_PER_ANGLE per orientation), each with
#: at least this share of the columns' weight, and at least MIN_SEPARATION (in log
#: offset) from a stronger parallel one.
MAX_CANDIDATES = 16
PEAKS_PER_ANGLE = 6
MIN_SHARE = 0.01
MIN_SEPARATION = 0.06
#: Misfit truncation (pixels of the working panorama) and costs (in pixel units x weight).
TRUNCATE_PX = 6.0
CORNER_COST = 12.0
OCCLUSION_COST = 18.0
#: A corner between two walls should lie where the switch happens: pixels of misfit
#: per column of distance between the corner's longitude and the switch.
CORNER_PLACE_COST = 3.0
#: Walls closer than this angle (degrees) count as parallel.
PARALLEL_DEG = 10.0
#: Walls along the ceiling (`follow_ceiling`): the ceiling line's height along a wall is
#: measured on up to HEADER_COLUMNS columns of its run next to a run of another wall,
#: with at least HEADER_MIN of them well seen (weight above HEADER_WEIGHT); a column's
#: ceiling follows a wall when its height there is within HEADER_TOL (log) of that; the
#: other run is given to the wall when HEADER_SHARE of its columns follow it, and the
#: two walls differ by at least HEADER_GAP (log, 1.5 HEADER_TOL) there, so the two
#: readings are told apart.
HEADER_COLUMNS = 24
HEADER_MIN = 6
HEADER_WEIGHT = 0.5
HEADER_TOL = 0.08
HEADER_SHARE = 0.6
HEADER_GAP = 0.12
#: Smallest plausible floor area, in units of h^2: a walk-in closet (0.6 m^2 at 1.6 m).
MIN_AREA = 0.25
_INF = 1e18


@dataclass(frozen=True)
class Observation:
    """One boundary per column: plane height z (units of h, floor -1), latitudes (W,)
    radians and weights (W,) >= 0."""

    z: float
    lat: np.ndarray
    weight: np.ndarray


@dataclass(frozen=True)
class Line:
    """A wall line n . p = c with unit outward normal n = (cos phi, sin phi), c > 0."""

    phi: float
    c: float

    @property
    def normal(self) -> np.ndarray:
        return np.array([math.cos(self.phi), math.sin(self.phi)])


def _points(lon: np.ndarray, observations: list[Observation]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Floor-plan points (K, W, 2), weights (K, W) and directions (W, 2) of the columns."""
    d = np.stack([np.sin(lon), np.cos(lon)], axis=1)
    pts, wts = [], []
    for ob in observations:
        with np.errstate(divide="ignore", invalid="ignore"):
            r = ob.z / np.tan(ob.lat)
        ok = np.isfinite(r) & (r > OFFSET_RANGE[0]) & (r < OFFSET_RANGE[1]) & (ob.weight > 0)
        pts.append(np.where(ok[:, None], r[:, None] * d, 0.0))
        wts.append(np.where(ok, ob.weight, 0.0))
    return np.stack(pts), np.stack(wts), d


def _local_lines(points: np.ndarray, weights: np.ndarray, pixel: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per column: normal angle phi (W,), offset c (W,) > 0 and a weight (W,) of a
    weighted total-least-squares line through the points of columns u-k..u+k (all
    observations together, wrapping). The weight falls as the points stray from the
    line by more than one pixel's worth of distance there (corners, clutter)."""
    K, W, _ = points.shape
    offsets = range(-LOCAL_HALF, LOCAL_HALF + 1)
    P = np.concatenate([np.roll(points, -o, axis=1) for o in offsets], axis=0)  # (K*(2k+1), W, 2)
    w = np.concatenate([np.roll(weights, -o, axis=1) for o in offsets], axis=0)  # (K*(2k+1), W)
    sw = np.maximum(w.sum(axis=0), 1e-12)
    mean = (w[..., None] * P).sum(axis=0) / sw[:, None]
    X = P - mean[None]
    cxx = (w * X[..., 0] ** 2).sum(0) / sw
    cyy = (w * X[..., 1] ** 2).sum(0) / sw
    cxy = (w * X[..., 0] * X[..., 1]).sum(0) / sw
    # Normal = eigenvector of the smaller eigenvalue of the 2x2 covariance.
    phi = 0.5 * np.arctan2(2 * cxy, cxx - cyy) + 0.5 * math.pi
    small = 0.5 * (cxx + cyy) - np.sqrt(0.25 * (cxx - cyy) ** 2 + cxy**2)
    c = mean[:, 0] * np.cos(phi) + mean[:, 1] * np.sin(phi)
    phi = np.where(c < 0, phi + math.pi, phi)
    c = np.abs(c)
    # One pixel of latitude at floor distance r (units of h) moves the point by about
    # pixel * (1 + r^2): far walls are noisier and must not be judged as near ones.
    r = np.linalg.norm(mean, axis=1)
    noise = pixel * (1.0 + r * r)
    quality = np.exp(-0.5 * np.maximum(small, 0.0) / noise**2) * np.minimum(sw / (len(offsets) * 0.5), 1.0)
    # A line seen almost edge-on (passing the camera much closer than its points, as
    # across an occlusion jump) says nothing about where a wall is.
    quality = np.where((c > OFFSET_RANGE[0]) & (c > MIN_INCIDENCE_COS * r), quality, 0.0)
    return np.mod(phi, 2 * math.pi), c, quality


def dominant_yaw(phi: np.ndarray, weight: np.ndarray) -> float:
    """Manhattan yaw in [0, pi/2) from local wall normals: the mode of phi modulo 90
    degrees (walls at right angles agree there), refined by the circular mean of the
    normals within YAW_WINDOW_DEG of it. A mode, not a mean: corners and clutter give
    normals of every orientation."""
    bins = 180
    idx = np.mod(np.floor(np.mod(phi, 0.5 * math.pi) / (0.5 * math.pi) * bins).astype(np.int64), bins)
    hist = gaussian_filter(np.bincount(idx, weights=weight, minlength=bins), 2.0, mode="wrap")
    mode = (int(np.argmax(hist)) + 0.5) * 0.5 * math.pi / bins
    diff = np.angle(np.exp(4j * (phi - mode))) / 4.0
    near = np.abs(diff) < math.radians(YAW_WINDOW_DEG)
    if not near.any():
        return float(mode)
    return float(np.mod(mode + np.average(diff[near], weights=weight[near] + 1e-12), 0.5 * math.pi))


def _peaks_1d(hist: np.ndarray, min_sep_bins: int) -> list[int]:
    """Local maxima of a smoothed histogram, strongest first, none within min_sep_bins
    of a stronger one."""
    left = np.concatenate([[-np.inf], hist[:-1]])
    right = np.concatenate([hist[1:], [-np.inf]])
    maxima = np.nonzero((hist > 0) & (hist >= left) & (hist > right))[0]
    taken: list[int] = []
    for i in maxima[np.argsort(hist[maxima])[::-1]]:
        if all(abs(int(i) - j) >= min_sep_bins for j in taken):
            taken.append(int(i))
    return taken


def candidate_lines(
    phi: np.ndarray, c: np.ndarray, quality: np.ndarray, yaw: float | None, points: np.ndarray, weights: np.ndarray
) -> list[Line]:
    """Candidate walls (see the module docstring); yaw: the Manhattan yaw, or None for
    walls of any orientation. Samples are the columns' local lines and, for Manhattan
    rooms, also every floor-plan point (points (K, W, 2), weights (K, W)) projected on
    each wall orientation at POINT_SHARE of its weight, so a wall too short for a clean
    local line still shows. Offsets are binned in log c: a far wall's points scatter
    more, in proportion to its distance."""
    total = float(quality.sum())
    if total <= 0:
        raise Pano3DError(
            "no wall boundary was found in the panorama; the room layout cannot be estimated "
            "(use background.layout=box or given)"
        )
    manhattan = yaw is not None
    if yaw is not None:
        angles = yaw + 0.5 * math.pi * np.arange(4)
        diff = np.angle(np.exp(1j * (phi[:, None] - angles[None, :])))
        a_bin = np.argmin(np.abs(diff), axis=1)
        keep = np.abs(diff[np.arange(len(phi)), a_bin]) < math.radians(20.0)
        a_bin, c, quality, phi = a_bin[keep], c[keep], quality[keep], phi[keep]
        normals = np.stack([np.cos(angles), np.sin(angles)], axis=1)
        proj = points.reshape(-1, 2) @ normals.T  # (K*W, 4)
        pw = np.repeat(weights.reshape(-1, 1), 4, axis=1) * POINT_SHARE
        ok = (proj > OFFSET_RANGE[0]) & (pw > 0)
        a_bin = np.concatenate([a_bin, np.nonzero(ok)[1]])
        c = np.concatenate([c, proj[ok]])
        quality = np.concatenate([quality, pw[ok]])
        phi = np.concatenate([phi, angles[np.nonzero(ok)[1]]])
    else:
        n_ang = int(round(360.0 / ANGLE_BIN_DEG))
        a_bin = np.mod(np.round(np.degrees(phi) / ANGLE_BIN_DEG).astype(np.int64), n_ang)
        angles = np.radians(np.arange(n_ang) * ANGLE_BIN_DEG)
    lo, hi = math.log(OFFSET_RANGE[0]), math.log(OFFSET_RANGE[1])
    n_off = int(math.ceil((hi - lo) / LOG_OFFSET_BIN))
    logc = np.log(np.clip(c, *OFFSET_RANGE))
    c_bin = np.clip(((logc - lo) / LOG_OFFSET_BIN).astype(np.int64), 0, n_off - 1)
    hist = np.zeros((len(angles), n_off))
    np.add.at(hist, (a_bin, c_bin), quality)
    hist = gaussian_filter(hist, sigma=(0.0 if manhattan else 1.0, OFFSET_SMOOTH), mode=("wrap", "nearest"))
    sep = int(round(MIN_SEPARATION / LOG_OFFSET_BIN))
    found: list[tuple[float, Line]] = []
    for ai in range(len(angles)):
        for ci in _peaks_1d(hist[ai], sep)[:PEAKS_PER_ANGLE]:
            # The peak's members: samples of that orientation near its offset.
            centre = lo + (ci + 0.5) * LOG_OFFSET_BIN
            near = (a_bin == ai) & (np.abs(logc - centre) < 0.5 * MIN_SEPARATION)
            support = float(quality[near].sum())
            if support < MIN_SHARE * total:
                continue
            value = _weighted_median(c[near], quality[near])
            ang = angles[ai] if manhattan else _circular_mean(phi[near], quality[near], angles[ai])
            found.append((support, Line(float(ang), float(value))))
    found.sort(key=lambda t: -t[0])
    return [line for _, line in _suppress_repeats(found)[:MAX_CANDIDATES]]


def enclose(
    lines: list[Line], lon: np.ndarray, points: np.ndarray, weights: np.ndarray, yaw: float | None
) -> list[Line]:
    """`lines` plus walls for the columns whose ray meets none of them (a wall with too
    little evidence to be a candidate): one facing the middle of those columns (at the
    nearest Manhattan orientation), at the median distance of their points, or of all
    points when they have none."""
    d = np.stack([np.sin(lon), np.cos(lon)], axis=1)
    lines = list(lines)
    for _ in range(4):
        missing = ~np.isfinite(_hits(lines, d)).any(axis=0) if lines else np.ones(len(lon), bool)
        if not missing.any():
            return lines
        # The middle of the first run of uncovered columns (circularly).
        centre = np.angle(np.exp(1j * (0.5 * math.pi - lon[missing])).sum())
        n = np.array([math.cos(centre), math.sin(centre)])
        phi = math.atan2(n[1], n[0])
        if yaw is not None:
            axes = yaw + 0.5 * math.pi * np.arange(4)
            phi = float(axes[np.argmax(np.cos(axes - phi))])
            n = np.array([math.cos(phi), math.sin(phi)])
        sel = weights[:, missing] > 0
        proj = points[:, missing] @ n
        pool = proj[sel] if sel.any() else (points[weights > 0] @ n)
        pool = pool[pool > 0]
        lines.append(Line(phi, float(np.median(pool)) if len(pool) else 1.0))
    return lines


def _suppress_repeats(found: list[tuple[float, Line]]) -> list[tuple[float, Line]]:
    """Drop candidates that nearly repeat a stronger one (parallel, offsets within
    half MIN_SEPARATION in log) once refinement has moved them."""
    kept: list[tuple[float, Line]] = []
    for score, line in found:
        if all(
            abs(np.angle(np.exp(1j * (line.phi - k.phi)))) > math.radians(PARALLEL_DEG)
            or abs(math.log(line.c / k.c)) > 0.5 * MIN_SEPARATION
            for _, k in kept
        ):
            kept.append((score, line))
    return kept


def _weighted_median(x: np.ndarray, w: np.ndarray) -> float:
    order = np.argsort(x)
    cw = np.cumsum(w[order])
    return float(x[order][np.searchsorted(cw, 0.5 * cw[-1])])


def _circular_mean(phi: np.ndarray, w: np.ndarray, default: float) -> float:
    z = (w * np.exp(1j * phi)).sum()
    return float(np.angle(z)) if abs(z) > 1e-12 else default


def _hits(lines: list[Line], d: np.ndarray) -> np.ndarray:
    """(L, W) distance along each column's direction to each line (inf behind, or
    beyond OFFSET_RANGE)."""
    n = np.stack([line.normal for line in lines])  # (L, 2)
    c = np.array([line.c for line in lines])
    nd = n @ d.T
    with np.errstate(divide="ignore"):
        t = c[:, None] / nd
    # A wall met only beyond the plausible range is no wall for that column.
    return np.where((nd > 1e-6) & (t < OFFSET_RANGE[1]), t, np.inf)


def _misfit(lines: list[Line], d: np.ndarray, observations: list[Observation], pixel: float) -> np.ndarray:
    """(L, W) truncated image-space misfit of each line in each column, weighted."""
    t = _hits(lines, d)
    cost = np.zeros_like(t)
    for ob in observations:
        pred = np.arctan2(ob.z, t)  # inf -> 0 lat: a line behind is never right
        err = np.minimum(np.abs(pred - ob.lat[None, :]) / pixel, TRUNCATE_PX)
        cost += ob.weight[None, :] * np.nan_to_num(err, nan=TRUNCATE_PX)
    return np.where(np.isfinite(t), cost, _INF)


def _intersection(a: Line, b: Line) -> np.ndarray | None:
    M = np.stack([a.normal, b.normal])
    if abs(np.linalg.det(M)) < math.sin(math.radians(PARALLEL_DEG)):
        return None
    return np.linalg.solve(M, np.array([a.c, b.c]))


def _corner_cost(gap: np.ndarray) -> np.ndarray:
    """Cost of a corner whose longitude is `gap` columns from the switch between walls."""
    return CORNER_COST + CORNER_PLACE_COST * np.maximum(gap - 1.0, 0.0)


def _occlusion_ok(a: Line, b: Line, switch_lon: np.ndarray) -> np.ndarray:
    """Whether wall a handing over to wall b at the switch longitudes can be an
    occlusion seen from the camera. The nearer wall must end in an edge that hides
    what lies behind it: a nearer wall a (before the switch) must be receding there
    (the switch past the foot of its perpendicular), a nearer wall b (after it) must
    be approaching (the switch before its foot). Otherwise the wall joining them would
    face the camera and show in the panorama; in particular a wall never reappears
    after a farther one seen through it."""
    d = np.stack([np.sin(switch_lon), np.cos(switch_lon)], axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        ta = a.c / (d @ a.normal)
        tb = b.c / (d @ b.normal)
    a_near = np.where(ta > 0, ta, np.inf) < np.where(tb > 0, tb, np.inf)
    foot_a = math.atan2(a.normal[0], a.normal[1])
    foot_b = math.atan2(b.normal[0], b.normal[1])
    past_a = np.angle(np.exp(1j * (switch_lon - foot_a))) > 0
    before_b = np.angle(np.exp(1j * (switch_lon - foot_b))) < 0
    return np.where(a_near, past_a, before_b)


def _transition_costs(lines: list[Line], lon: np.ndarray) -> np.ndarray:
    """(W, L, L) cost of switching from wall i (column u-1) to wall j (column u): a
    corner where the two walls meet, or an occlusion where `_occlusion_ok` allows one
    (parallel walls on opposite sides can never follow each other)."""
    L, W = len(lines), len(lon)
    switch = lon - math.pi / W  # half a column before each centre
    cost = np.zeros((W, L, L))
    for i, a in enumerate(lines):
        for j, b in enumerate(lines):
            if i == j:
                continue
            occlusion = np.where(_occlusion_ok(a, b, switch), OCCLUSION_COST, _INF)
            corner = _intersection(a, b)
            if corner is None:
                cost[:, i, j] = occlusion if float(a.normal @ b.normal) > 0 else _INF
                continue
            cost[:, i, j] = np.minimum(_corner_cost(_corner_gap(corner, switch, W)), occlusion)
    return cost


def _corner_gap(corner: np.ndarray, switch_lon: np.ndarray, W: int) -> np.ndarray:
    """Columns (of W) between a corner's longitude and switch longitudes."""
    corner_lon = math.atan2(corner[0], corner[1])
    return np.abs(np.angle(np.exp(1j * (switch_lon - corner_lon)))) / (2 * math.pi / W)


def _viterbi(unary: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """(W,) labels minimising unary (L, W) plus transitions (W, L, L), run over two
    turns of the columns (so the path wraps across the seam); the second turn's labels."""
    L, W = unary.shape
    acc = unary[:, 0].copy()
    back = np.zeros((2 * W, L), np.int64)
    for k in range(1, 2 * W):
        u = k % W
        total = acc[:, None] + trans[u]  # (from, to)
        back[k] = np.argmin(total, axis=0)
        acc = total[back[k], np.arange(L)] + unary[:, u]
    label = np.empty(2 * W, np.int64)
    label[-1] = int(np.argmin(acc))
    for k in range(2 * W - 1, 0, -1):
        label[k - 1] = back[k, label[k]]
    return label[W:]


def _runs(labels: np.ndarray) -> list[tuple[int, int]]:
    """Circular runs (label, first column) in column order, starting after a change."""
    changes = np.nonzero(labels != np.roll(labels, 1))[0]
    if len(changes) == 0:
        return [(int(labels[0]), 0)]
    return [(int(labels[u]), int(u)) for u in changes]


def _relabel(labels: np.ndarray, step: Callable[[np.ndarray, list[tuple[int, int]]], bool]) -> np.ndarray:
    """A copy of the (W,) labels after `step` (which changes one stretch of the copy in
    place, given its runs, and says whether it did) has run until it changes nothing, or
    fewer than three runs are left; at most W times."""
    labels = labels.copy()
    for _ in range(len(labels)):
        runs = _runs(labels)
        if len(runs) < 3 or not step(labels, runs):
            break
    return labels


def close_openings(labels: np.ndarray, lines: list[Line], d: np.ndarray) -> np.ndarray:
    """(W,) labels with every opening closed: where the path leaves a wall and comes
    back to the same wall, and that wall's line lies in front of everything seen in
    between, the camera looked through a gap in it (a door, a window, a passage to
    another room) and the room's wall runs across. d: (W, 2) column directions."""
    t = _hits(lines, d)
    W = len(labels)

    def close_one(labels: np.ndarray, runs: list[tuple[int, int]]) -> bool:
        for i, (a, _) in enumerate(runs):
            end = runs[(i + 1) % len(runs)][1]  # first column after run i
            for k in range(2, len(runs)):
                b, start = runs[(i + k) % len(runs)]
                if b != a:
                    continue
                cols = np.arange(end, end + (start - end) % W) % W
                if np.all(np.isfinite(t[a, cols]) & (t[a, cols] < t[labels[cols], cols])):
                    labels[cols] = a
                    return True
                break
        return False

    return _relabel(labels, close_one)


def _header_height(lat: np.ndarray, weight: np.ndarray, t: np.ndarray) -> tuple[float, float]:
    """(median height, share of columns within HEADER_TOL of it) of a ceiling line seen
    at latitudes lat (n,) with weights (n,) on a wall t (n,) away, in units of h; (nan,
    0) with fewer than HEADER_MIN well-seen columns."""
    ok = (weight > HEADER_WEIGHT) & np.isfinite(t) & (lat > 0)
    if ok.sum() < HEADER_MIN:
        return math.nan, 0.0
    g = np.tan(lat[ok]) * t[ok]
    q = float(np.median(g))
    return q, float(np.mean(np.abs(np.log(g / q)) < HEADER_TOL))


def follow_ceiling(labels: np.ndarray, lines: list[Line], d: np.ndarray, header: Observation) -> np.ndarray:
    """(W,) labels where the ceiling says the floor left a wall b that runs on: next to
    a run of b, a run of another wall (farther: seen through a door; nearer: furniture
    against b hiding the floor-wall line) whose ceiling boundary (header: traced on its
    own, latitudes and weights (W,), z the room's ceiling/camera ratio) runs on at the
    height it has along b. The run is given to b. Heights are measured along b's own
    run, so a ratio that is somewhat off does not matter, except to tell two parallel
    walls apart (they read one line at heights in proportion to their distances): b
    must read the line nearer the room's ceiling height than the run's own wall does.
    A recess or an L-shaped room's other arm has its ceiling line on its own walls,
    and stays. d: (W, 2) column directions."""
    t = _hits(lines, d)
    W = len(labels)

    def follow_one(labels: np.ndarray, runs: list[tuple[int, int]]) -> bool:
        def columns(k: int) -> np.ndarray:
            start, end = runs[k % len(runs)][1], runs[(k + 1) % len(runs)][1]
            return np.arange(start, start + ((end - start) % W or W)) % W

        for i, (a, _) in enumerate(runs):
            cols = columns(i)
            ta = t[a, cols]
            for side in (-1, 1):
                b = runs[(i + side) % len(runs)][0]
                if b == a:
                    continue
                # The columns of b's run next to the opening.
                b_cols = columns(i + side)
                near = b_cols[-HEADER_COLUMNS:] if side < 0 else b_cols[:HEADER_COLUMNS]
                tb = t[b, cols]
                if not (np.all(np.isfinite(tb)) and abs(float(np.median(np.log(ta / tb)))) > HEADER_GAP):
                    continue
                q, steady = _header_height(header.lat[near], header.weight[near], t[b, near])
                if not (np.isfinite(q) and steady >= HEADER_SHARE):
                    continue
                seen = header.weight[cols] > HEADER_WEIGHT
                tan = np.maximum(np.tan(header.lat[cols]), 1e-9)
                on_b = seen & (np.abs(np.log(tan * tb / q)) < HEADER_TOL)
                # Parallel walls read the same line at heights in proportion to their
                # distances: the room's ceiling height (the ratio) tells which one it is on.
                q_a = float(np.median(tan[seen] * ta[seen])) if seen.any() else math.nan
                closer = abs(math.log(q / header.z)) < abs(math.log(q_a / header.z)) if q_a > 0 else False
                if on_b.sum() >= HEADER_SHARE * len(cols) and closer:
                    labels[cols] = b
                    return True
        return False

    return _relabel(labels, follow_one)


def _switch_corners(a: Line, b: Line, switch_lon: float, W: int) -> list[np.ndarray]:
    """Corners where wall a (before the switch ray, in longitude order) hands over to
    wall b: their intersection, or for an occlusion a path hidden behind the nearer
    wall (`_transition_costs` decides which, and this repeats its decision)."""
    corner = _intersection(a, b)
    if corner is not None:
        occlusion = OCCLUSION_COST if bool(_occlusion_ok(a, b, np.array(switch_lon))) else _INF
        if float(_corner_cost(_corner_gap(corner, np.array(switch_lon), W))) <= occlusion:
            return [corner]
    d = np.array([math.sin(switch_lon), math.cos(switch_lon)])
    qa = a.c / float(a.normal @ d) * d
    qb = b.c / float(b.normal @ d) * d
    if corner is None:
        # Parallel: a wall perpendicular to the nearer one, through its end.
        near, q = (a, qa) if a.c < b.c else (b, qb)
        tangent = np.array([-near.normal[1], near.normal[0]])
        join = Line(math.atan2(tangent[1], tangent[0]), float(tangent @ q))
        ends = [_intersection(a, join), _intersection(join, b)]  # both exist: join crosses a and b
        return [p for p in ends if p is not None]
    # Not parallel: leave a perpendicular to a at its end, reach b perpendicular to it.
    ta = np.array([-a.normal[1], a.normal[0]])
    tb = np.array([-b.normal[1], b.normal[0]])
    hidden = _intersection(
        Line(math.atan2(ta[1], ta[0]), float(ta @ qa)), Line(math.atan2(tb[1], tb[0]), float(tb @ qb))
    )
    return [qa, hidden, qb] if hidden is not None else [qa, qb]


def polygon_from_walls(lines: list[Line], labels: np.ndarray, lon: np.ndarray) -> np.ndarray:
    """(N, 2) counter-clockwise polygon from each column's wall (see the module docstring)."""
    runs = _runs(labels)
    if len(runs) < 3:
        raise Pano3DError(
            f"only {len(runs)} wall(s) found around the camera; a room needs at least 3 "
            "(use background.layout=box or given)"
        )
    W = len(lon)
    step = 2 * math.pi / W
    corners: list[np.ndarray] = []
    for k, (j, start) in enumerate(runs):
        corners += _switch_corners(lines[runs[k - 1][0]], lines[j], float(lon[start] - 0.5 * step), W)
    poly = np.array(corners)[::-1]  # lon order is clockwise seen from above
    return _clean(poly)


def _clean(poly: np.ndarray) -> np.ndarray:
    """Drop repeated and collinear corners."""
    keep = []
    n = len(poly)
    for k in range(n):
        p0, p1, p2 = poly[k - 1], poly[k], poly[(k + 1) % n]
        e1, e2 = p1 - p0, p2 - p1
        if np.linalg.norm(e1) < 1e-6:
            continue
        cross = e1[0] * e2[1] - e1[1] * e2[0]
        if abs(cross) < 1e-9 * max(float(np.linalg.norm(e1) * np.linalg.norm(e2)), 1e-12) and float(e1 @ e2) > 0:
            continue
        keep.append(p1)
    return np.array(keep)


def check_polygon(poly: np.ndarray, min_area: float) -> None:
    """Raise a Pano3DError unless `poly` is a simple polygon around the origin."""
    if len(poly) < 3:
        raise Pano3DError("the fitted room has fewer than 3 corners")
    shape = Polygon(poly)
    if not shape.is_valid:
        raise Pano3DError("the fitted walls cross each other (the boundary evidence is inconsistent)")
    if not shape.contains(Point(0.0, 0.0)):
        raise Pano3DError("the fitted room does not contain the camera")
    if shape.area < min_area:
        raise Pano3DError(f"the fitted room is implausibly small ({shape.area:.2f} in units of the camera height)")


@dataclass(frozen=True)
class WallFit:
    """A fitted floor polygon (N, 2), counter-clockwise, in units of the camera height,
    and its misfit: the mean image-space misfit (pixels, truncated) per unit of
    observation weight of the walls it assigned."""

    polygon: np.ndarray
    misfit: float


def fit_floor_polygon(
    lon: np.ndarray,
    observations: list[Observation],
    pixel: float,
    manhattan: bool = True,
    header: Observation | None = None,
) -> WallFit:
    """The floor polygon (camera at the origin, world x-y) from per-column boundary
    observations; `pixel` is the working panorama's angular pixel size (radians).
    header: the ceiling boundary traced on its own (z: the measured ceiling/camera
    ratio, which tells parallel walls apart), for `follow_ceiling`; None skips that
    step. The misfit is that of the walls before headers bridge openings (a bridged
    opening's floor is another room's, not a misfit).
    Raises Pano3DError when no valid room can be formed."""
    points, weights, d = _points(lon, observations)
    phi, c, quality = _local_lines(points, weights, pixel)
    yaw = dominant_yaw(phi, quality) if manhattan else None
    lines = enclose(candidate_lines(phi, c, quality, yaw, points, weights), lon, points, weights, yaw)
    if len(lines) < 3:
        raise Pano3DError(
            f"only {len(lines)} candidate wall(s) in the panorama; a room needs at least 3 "
            "(use background.layout=box or given)"
        )
    unary = _misfit(lines, d, observations, pixel)
    labels = close_openings(_viterbi(unary, _transition_costs(lines, lon)), lines, d)
    poly = polygon_from_walls(lines, labels, lon)
    check_polygon(poly, MIN_AREA)
    total = sum(float(ob.weight.sum()) for ob in observations)
    fit = WallFit(poly, float(unary[labels, np.arange(len(lon))].sum()) / max(total, 1e-12))
    if header is None:
        return fit
    bridged = follow_ceiling(labels, lines, d, header)
    if np.array_equal(bridged, labels):
        return fit
    try:
        poly = polygon_from_walls(lines, bridged, lon)
        check_polygon(poly, MIN_AREA)
    except Pano3DError:
        return fit  # walls run across the opening do not close a room: keep what was seen
    return WallFit(poly, fit.misfit)
