"""Floor-wall and ceiling-wall boundaries of a panorama, one latitude per column.

Classical and weight-free. Every wall is a vertical plane from floor to ceiling, so a
column's two boundaries see the same wall distance r: tan(lat_c) = ratio tan(-lat_f),
with one ratio = (ceiling z) / (camera height) for the whole room. The two are
therefore traced together, as one path over the columns (a dynamic programme that
wraps across the seam, keeps the boundary continuous and allows the jumps of
occluding corners), and a boundary hidden by an object follows the other one.

A boundary should sit on a horizontal step edge (lines inside a surface, such as
tile grout, are suppressed) and separate wall-like pixels from floor- or ceiling-like
ones (region term). The region term needs colour and texture models of the surfaces,
which the image itself provides: a first pass on edges alone segments each column,
and the models learnt from those segments drive the second pass. Edges then place
each boundary to a fraction of a row, and the ratio is measured on the result.

Both passes are kept as hypotheses; the wall fit keeps the one its walls explain
best. Pixels covered by object masks (`occluded`) carry no evidence: their edges and
colours are ignored, and columns whose boundary runs through them get a low weight,
so the layout fit relies on the visible parts of the walls.

All arrays are at the working resolution h x 2h; latitudes follow conventions 2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter

from pipeline.geometry.equirect import pixel_grid_lonlat

#: Surface samples keep this far (degrees) from the first pass's boundaries.
SAMPLE_MARGIN_DEG = 2.0
#: Boundaries are searched between these latitudes (degrees, either cap).
SEARCH_MIN_DEG, SEARCH_MAX_DEG = 1.5, 82.0
#: Energy weights: edge evidence, region evidence (per row of a 256-row panorama), the
#: cost per row of boundary slope between neighbouring columns (same rows) and the
#: flat cost of a jump (an occluding corner).
EDGE_WEIGHT = 1.0
REGION_WEIGHT = 0.1
SLOPE_COST = 0.1
JUMP_COST = 1.5
#: Edge strength assumed where an object hides the image when tracing the boundary:
#: it may well run there (an edge at the 90th percentile of the image's contrasts
#: scores 0.5). The ratio search assumes none, so it rests on what is seen.
HIDDEN_EDGE = 0.4
#: Rows of the wide window of the step-edge test.
EDGE_WIDE = 5
#: Range searched for (ceiling z) / (camera height).
RATIO_RANGE = (0.2, 2.5)
#: Prior on (ceiling z) / (camera height): log-normal around the ratio of the layout's
#: camera (1.6 m) and ceiling (2.7 m) priors, wide enough for any room a person stands
#: in (ceilings 2.2-4 m, cameras 1-1.8 m: ratios 0.3-2 within two deviations), and
#: weighted per scored column, so it only settles ratios the image leaves open.
RATIO_PRIOR = (0.69, 0.5)
RATIO_PRIOR_WEIGHT = 0.05
#: The ratio search scores every RATIO_STRIDE-th column.
RATIO_STRIDE = 2
#: Band rows searched around the traced boundary for its sharpest edge.
REFINE_ROWS = 2
#: Columns are padded by this share of the width on both sides so the path wraps.
WRAP_PAD = 0.125
#: Feature histogram bins: L*, a*, b* (CIELAB) and log grain.
_BINS = (8, 24, 24, 6)
_RANGES = ((0.0, 100.0), (-60.0, 60.0), (-60.0, 60.0), (-3.0, 1.5))


@dataclass(frozen=True)
class Boundaries:
    """Per column (W,): floor-wall and ceiling-wall boundary latitudes (radians) and
    weights in [0, 1] (0: no evidence, e.g. hidden by an object); ratio: ceiling z over
    camera height, (ceiling_height - h) / h."""

    floor_lat: np.ndarray
    floor_weight: np.ndarray
    ceiling_lat: np.ndarray
    ceiling_weight: np.ndarray
    ratio: float
    #: The ceiling boundary traced on its own, not tied to the floor's by the ratio
    #: (`_trace_joint`): latitudes and weights (W,), or None when not traced. Where the
    #: floor runs on through a door into the next room, the ceiling usually stops at the
    #: wall above the door; the joint trace cannot tell, this one can.
    free_ceiling_lat: np.ndarray | None = None
    free_ceiling_weight: np.ndarray | None = None


def smoothed_lab(rgb: np.ndarray) -> np.ndarray:
    """(h, W, 3) CIELAB of an RGB uint8 image, smoothed by a 1-pixel Gaussian."""
    lab = cv2.cvtColor(rgb.astype(np.float32) / 255.0, cv2.COLOR_RGB2Lab)
    return cv2.GaussianBlur(lab, (0, 0), 1.0, borderType=cv2.BORDER_REFLECT)


def _grain(rgb: np.ndarray) -> np.ndarray:
    """(h, W) log of the local (3 x 3) RMS of the lightness minus its 3 x 3 mean: the
    fine texture that tells painted plaster from smooth tiles or stone of a similar
    colour."""
    L = cv2.cvtColor(rgb.astype(np.float32) / 255.0, cv2.COLOR_RGB2Lab)[..., 0]
    high = L - cv2.blur(L, (3, 3), borderType=cv2.BORDER_REFLECT)
    return np.log(np.sqrt(cv2.blur(high * high, (3, 3), borderType=cv2.BORDER_REFLECT)) + 0.05)


def _histogram(feat: np.ndarray, select: np.ndarray) -> np.ndarray:
    """Smoothed, normalised feature histogram of the selected pixels (a density over bins)."""
    hist, _ = np.histogramdd(feat[select].reshape(-1, feat.shape[-1]), bins=_BINS, range=_RANGES)
    hist = gaussian_filter(hist, sigma=1.0, mode="nearest") + 1e-3 / hist.size
    return hist / hist.sum()


def _bin_index(feat: np.ndarray) -> tuple[np.ndarray, ...]:
    idx = []
    for c, (n, (lo, hi)) in enumerate(zip(_BINS, _RANGES)):
        idx.append(np.clip(((feat[..., c] - lo) / (hi - lo) * n).astype(np.int64), 0, n - 1))
    return tuple(idx)


def _cap_probability(feat: np.ndarray, cap: np.ndarray, wall: np.ndarray) -> np.ndarray:
    """(h, W) P(cap | features) between a cap class and the wall class, equal priors."""
    if cap.sum() < 16 or wall.sum() < 16:
        return np.full(feat.shape[:2], 0.5)
    idx = _bin_index(feat)
    p_cap = _histogram(feat, cap)[idx]
    p_wall = _histogram(feat, wall)[idx]
    return p_cap / (p_cap + p_wall)


def _step(lab: np.ndarray, k: int, statistic) -> np.ndarray:
    """(h, W) colour distance between `statistic` (np.mean or np.median) of the k rows
    above each row and of the k rows from it down (rows clamp at the poles)."""
    h = lab.shape[0]
    v = np.arange(h)
    above = statistic(np.stack([lab[np.clip(v - j, 0, h - 1)] for j in range(1, k + 1)]), axis=0)
    below = statistic(np.stack([lab[np.clip(v + j, 0, h - 1)] for j in range(k)]), axis=0)
    return np.linalg.norm(above - below, axis=-1)


def _vertical_edges(lab: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """(h, W) strength in [0, 1) of a horizontal step edge just above each row (between
    rows v - 1 and v); NaN (unknown) where the window touches a hidden pixel.

    A step between two surfaces separates the medians of the EDGE_WIDE rows on either
    side; a thin line inside a surface (tile grout, a plank seam) does not, as the
    medians skip it. The strength is the smaller of that median contrast and the 2-row
    mean contrast (which places the step to the row)."""
    g = np.minimum(_step(lab, 2, np.mean), _step(lab, EDGE_WIDE, np.median))
    hidden = ~visible
    near = np.zeros_like(hidden)
    for k in range(-2, 2):  # rows v-2 .. v+1 feed the 2-row step
        near |= np.roll(hidden, -k, axis=0)
    ok = ~near
    scale = max(float(np.percentile(g[ok], 90)) if ok.any() else 1.0, 1.0)
    return np.where(ok, g / (g + scale), np.nan)


def _region_cost(p_cap: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """(n, W) cost of a boundary before band row b (rows < b wall, rows >= b cap), up
    to a per-column constant: with s = 2 P(cap) - 1 on visible rows (0 on hidden ones),
    sum_{v < b} s_v - sum_{v >= b} s_v = 2 sum_{v < b} s_v - sum_v s_v."""
    s = np.where(visible, 2.0 * p_cap - 1.0, 0.0)
    before = np.concatenate([np.zeros((1, s.shape[1])), np.cumsum(s, axis=0)[:-1]])
    return 2.0 * before


def _accumulate(unary: np.ndarray, slope: float, jump: float) -> np.ndarray:
    """Dynamic programme over (..., n, C) unary costs, one row per column: moving k rows
    between neighbouring columns costs min(slope k, jump) (truncated L1: gradual
    slopes pay per row, the jump at an occluding corner pays once). Returns the
    (..., n, C) cost of the best path ending at each (row, column); leading axes are
    independent problems solved together. The L1 min-convolution is two running
    minima; the truncation is one more minimum."""
    n, C = unary.shape[-2:]
    rows = np.arange(n, dtype=np.float64)
    acc = np.empty_like(unary)
    acc[..., 0] = unary[..., 0]
    for c in range(1, C):
        prev = acc[..., c - 1]
        down = np.minimum.accumulate(prev - slope * rows, axis=-1) + slope * rows
        up = np.flip(np.minimum.accumulate(np.flip(prev + slope * rows, -1), axis=-1), -1) - slope * rows
        acc[..., c] = unary[..., c] + np.minimum(np.minimum(down, up), prev.min(axis=-1, keepdims=True) + jump)
    return acc


def _trace(unary: np.ndarray, slope: float, jump: float) -> np.ndarray:
    """(C,) row indices of the minimum-cost path of `_accumulate`."""
    acc = _accumulate(unary, slope, jump)
    rows = np.arange(unary.shape[0], dtype=np.float64)
    path = np.empty(unary.shape[1], np.int64)
    path[-1] = int(np.argmin(acc[:, -1]))
    for c in range(unary.shape[1] - 2, -1, -1):
        path[c] = int(np.argmin(acc[:, c] + np.minimum(slope * np.abs(rows - path[c + 1]), jump)))
    return path


def _wrap(a: np.ndarray, pad: int) -> np.ndarray:
    return np.concatenate([a[:, -pad:], a, a[:, :pad]], axis=1)


def _separability(p_cap: np.ndarray, cap: np.ndarray, wall: np.ndarray) -> float:
    """How well the colour model tells the cap from the wall on its own samples, in [0, 1]:
    mean P(cap) on cap samples minus mean P(cap) on wall samples."""
    if cap.sum() < 16 or wall.sum() < 16:
        return 0.0
    return float(np.clip(p_cap[cap].mean() - p_cap[wall].mean(), 0.0, 1.0))


def _band_unary(edges: np.ndarray, p_cap: np.ndarray, visible: np.ndarray, separability: float) -> np.ndarray:
    """(n, W) cost of a boundary before each band row (rows run from the horizon outward).

    Per-row weights are for a 256-row panorama, so a boundary misplaced by k rows costs
    the same share of the cap at any working resolution. A colour model that cannot
    tell the surfaces apart gets no say."""
    n = edges.shape[0]
    region = REGION_WEIGHT * separability * 256.0 / (2 * n) * _region_cost(p_cap, visible)
    return region - EDGE_WEIGHT * edges


def _ratio_cost(
    floor_u: np.ndarray, ceiling_u: np.ndarray, floor_lat: np.ndarray, ceiling_lat: np.ndarray, ratio: float
) -> np.ndarray:
    """(n_f, W) joint cost of a wall whose floor boundary is at floor-band row i: the
    floor cost there plus the ceiling cost where that wall meets the ceiling, for
    (ceiling z) / (camera height) = ratio: tan(lat_c) = ratio tan(-lat_f)."""
    partner = np.arctan(ratio * np.tan(-floor_lat))
    # The ceiling band runs from the horizon up, so its latitudes increase: interpolate on them.
    j = np.interp(partner, ceiling_lat, np.arange(len(ceiling_lat)), left=np.nan, right=np.nan)
    j0 = np.floor(np.nan_to_num(j, nan=0.0)).astype(np.int64).clip(0, len(ceiling_lat) - 2)
    t = (np.nan_to_num(j, nan=0.0) - j0)[:, None]
    c = ceiling_u[j0] * (1 - t) + ceiling_u[j0 + 1] * t
    c[np.isnan(j)] = ceiling_u.max()
    return floor_u + c


def _best_ratio(
    floor_u: np.ndarray,
    ceiling_u: np.ndarray,
    floor_lat: np.ndarray,
    ceiling_lat: np.ndarray,
    slope: float,
    jump: float,
) -> float:
    """The ratio whose best joint path over the columns, plus the ratio's prior
    (RATIO_PRIOR), costs least (grid search in log ratio on every RATIO_STRIDE-th
    column, then a finer grid around the best). Scoring
    whole paths, not columns, matters: a regular floor texture offers some edge near any
    row of one column, but no continuous path of them that a wrong ratio could follow."""
    fu, cu = floor_u[:, ::RATIO_STRIDE], ceiling_u[:, ::RATIO_STRIDE]

    prior = 0.5 * RATIO_PRIOR_WEIGHT * fu.shape[1]

    def best(ratios: np.ndarray) -> float:
        joint = np.stack([_ratio_cost(fu, cu, floor_lat, ceiling_lat, r) for r in ratios])
        z = (np.log(ratios) - math.log(RATIO_PRIOR[0])) / RATIO_PRIOR[1]
        cost = _accumulate(joint, slope, jump)[..., -1].min(axis=-1) + prior * z * z
        return float(ratios[int(np.argmin(cost))])

    coarse = best(np.exp(np.linspace(np.log(RATIO_RANGE[0]), np.log(RATIO_RANGE[1]), 48)))
    return best(coarse * np.exp(np.linspace(-0.05, 0.05, 11)))


def _weights(rows: np.ndarray, edges: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """(W,) trust in a traced boundary: the visible share of the rows around it times
    its edge strength."""
    n, W = edges.shape
    cols = np.arange(W)
    r = np.clip(np.round(rows).astype(np.int64), 0, n - 1)
    window = np.stack([visible[np.clip(r + k, 0, n - 1), cols] for k in range(-3, 4)])
    return window.mean(axis=0) * np.clip(2.0 * edges[r, cols], 0.0, 1.0)


def _refine(rows: np.ndarray, fine: np.ndarray, lat: np.ndarray) -> np.ndarray:
    """(W,) latitudes of the strongest fine edge within REFINE_ROWS band rows of each
    column's traced row, to a fraction of a row by a parabola through its neighbours.
    fine (n, W): edge strength before each band row; lat (n,): the band's latitudes."""
    n, W = fine.shape
    cols = np.arange(W)
    cand = np.clip(
        np.round(rows).astype(np.int64)[None, :] + np.arange(-REFINE_ROWS, REFINE_ROWS + 1)[:, None], 0, n - 1
    )
    best = cand[np.argmax(fine[cand, cols], axis=0), cols]
    e0, e1, e2 = fine[np.clip(best - 1, 0, n - 1), cols], fine[best, cols], fine[np.clip(best + 1, 0, n - 1), cols]
    den = e0 - 2.0 * e1 + e2
    safe = np.where(den < -1e-9, den, -1.0)
    offset = np.where(den < -1e-9, np.clip(0.5 * (e0 - e2) / safe, -0.5, 0.5), 0.0)
    return np.interp(best + offset, np.arange(n), lat)


def _measured_ratio(
    floor_lat: np.ndarray, ceiling_lat: np.ndarray, floor_w: np.ndarray, ceiling_w: np.ndarray, fallback: float
) -> float:
    """Median of tan(lat_c) / tan(-lat_f) over the columns where both boundaries are
    well seen (fallback with fewer than 16 such columns)."""
    both = (floor_w > 0.5) & (ceiling_w > 0.5)
    if both.sum() < 16:
        return fallback
    return float(np.median(np.tan(ceiling_lat[both]) / np.tan(-floor_lat[both])))


@dataclass(frozen=True)
class _Band:
    """The rows searched for one cap's boundary, from the horizon outward: panorama rows
    (n,), the latitude of the line before each (n,), and per (row, column): the step
    edge across that line (NaN where hidden), the fine edge, and visibility."""

    rows: np.ndarray
    lat: np.ndarray
    edges: np.ndarray
    fine: np.ndarray
    visible: np.ndarray

    def unary(self, p_cap: np.ndarray | None, separability: float, hidden_edge: float) -> np.ndarray:
        """(n, W) boundary cost with the cap model p_cap ((h, W), None: edges only)."""
        e = np.nan_to_num(self.edges, nan=hidden_edge)
        if p_cap is None:
            return -EDGE_WEIGHT * e
        return _band_unary(e, p_cap[self.rows], self.visible, separability)


def _band(sign: float, lat: np.ndarray, edges: np.ndarray, fine: np.ndarray, visible: np.ndarray) -> _Band:
    h = len(lat)
    deg = sign * np.degrees(lat)
    rows = np.nonzero((deg > SEARCH_MIN_DEG) & (deg < SEARCH_MAX_DEG))[0]
    if sign > 0:
        rows = rows[::-1]
    # The line before each band row and the edges across it (edges[v] lies between
    # rows v - 1 and v): for the floor the top of the row, for the ceiling its bottom.
    y = rows.astype(np.float64) if sign < 0 else rows + 1.0
    across = rows if sign < 0 else np.clip(rows + 1, 0, h - 1)
    return _Band(rows, math.pi * (0.5 - y / h), edges[across], fine[across], visible[rows])


def _trace_joint(
    floor: _Band, ceiling: _Band, models: dict | None, h: int
) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """One joint trace: (W,) floor-band rows, (W,) continuous ceiling-band rows, the
    ratio, and (W,) ceiling-band rows of the ceiling traced alone (same costs, no
    floor). models: {"floor": (p_cap, separability), "ceiling": ...} or None (edges only)."""

    def unaries(hidden_edge: float) -> tuple[np.ndarray, np.ndarray]:
        out = []
        for name, band in (("floor", floor), ("ceiling", ceiling)):
            p_cap, sep = models[name] if models else (None, 0.0)
            out.append(band.unary(p_cap, sep, hidden_edge))
        return out[0], out[1]

    slope = SLOPE_COST * 256.0 / h
    ratio = _best_ratio(*unaries(0.0), floor.lat, ceiling.lat, slope, JUMP_COST)
    floor_u, ceiling_u = unaries(HIDDEN_EDGE)
    joint = _ratio_cost(floor_u, ceiling_u, floor.lat, ceiling.lat, ratio)
    W = joint.shape[1]
    pad = int(W * WRAP_PAD)
    path = _trace(_wrap(joint, pad), slope, JUMP_COST)[pad : pad + W]
    c_rows = np.interp(np.arctan(ratio * np.tan(-floor.lat[path])), ceiling.lat, np.arange(len(ceiling.lat)))
    free = _trace(_wrap(ceiling_u, pad), slope, JUMP_COST)[pad : pad + W]
    return path, c_rows, ratio, free


def _models(feat: np.ndarray, floor: np.ndarray, wall: np.ndarray, ceiling: np.ndarray) -> dict:
    """Cap models from (h, W) bool samples of each surface: {"floor": (P(floor) map,
    separability), "ceiling": ...}."""
    out = {}
    for name, cap in (("floor", floor), ("ceiling", ceiling)):
        p_cap = _cap_probability(feat, cap, wall)
        out[name] = (p_cap, _separability(p_cap, cap, wall))
    return out


def _segment_samples(
    visible: np.ndarray, lat: np.ndarray, floor_lat: np.ndarray, ceiling_lat: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Samples from a traced segmentation of every column: floor below its floor
    boundary, ceiling above its ceiling boundary, wall between, each kept
    SAMPLE_MARGIN_DEG clear of the boundaries."""
    m = math.radians(SAMPLE_MARGIN_DEG)
    L = lat[:, None]
    floor, ceiling = L < floor_lat[None, :] - m, L > ceiling_lat[None, :] + m
    wall = (L > floor_lat[None, :] + m) & (L < ceiling_lat[None, :] - m)
    return visible & floor, visible & wall, visible & ceiling


def _finish(
    floor: _Band, ceiling: _Band, path: np.ndarray, c_rows: np.ndarray, ratio: float, free: np.ndarray
) -> Boundaries:
    """Weights, sub-row positions and the measured ratio of one joint trace (and of its
    free ceiling trace)."""
    fe, ce = np.nan_to_num(floor.edges, nan=0.0), np.nan_to_num(ceiling.edges, nan=0.0)
    floor_w, ceiling_w = _weights(path, fe, floor.visible), _weights(c_rows, ce, ceiling.visible)
    floor_lat, ceiling_lat = _refine(path, floor.fine, floor.lat), _refine(c_rows, ceiling.fine, ceiling.lat)
    return Boundaries(
        floor_lat,
        floor_w,
        ceiling_lat,
        ceiling_w,
        _measured_ratio(floor_lat, ceiling_lat, floor_w, ceiling_w, ratio),
        _refine(free, ceiling.fine, ceiling.lat),
        _weights(free, ce, ceiling.visible),
    )


def detect_boundaries(rgb: np.ndarray, occluded: np.ndarray) -> tuple[Boundaries, Boundaries]:
    """Boundary hypotheses of an (h, 2h, 3) uint8 panorama; occluded (h, 2h) bool marks
    pixels covered by objects (or otherwise without evidence).

    Two passes (module docstring): the first on edges alone, the second with the
    surface models learnt from the first. Both are returned, in that order: the
    second is usually the better, but where the image misleads its models (the blurred
    or patched poles of real captures) the first is, and the wall fit decides.
    """
    h = rgb.shape[0]
    lab = smoothed_lab(rgb)
    feat = np.concatenate([lab, _grain(rgb)[..., None]], axis=-1)
    visible = ~occluded
    _, lat = pixel_grid_lonlat(h)
    edges = _vertical_edges(lab, visible)
    fine = _step(lab, 1, np.mean)
    floor, ceiling = _band(-1.0, lat, edges, fine, visible), _band(1.0, lat, edges, fine, visible)
    first = _trace_joint(floor, ceiling, None, h)
    path, c_rows, _, _ = first
    c_lat = np.interp(c_rows, np.arange(len(ceiling.lat)), ceiling.lat)
    second = _trace_joint(floor, ceiling, _models(feat, *_segment_samples(visible, lat, floor.lat[path], c_lat)), h)
    return _finish(floor, ceiling, *first), _finish(floor, ceiling, *second)
