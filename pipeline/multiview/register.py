"""Registration of two panoramas of one room without poses.

1. SIFT on perspective tiles of each panorama, mutual ratio-test matches as unit
   bearings (`pipeline.multiview.features`).
2. The upright model (both cameras level: a yaw and a baseline direction) by adaptive
   RANSAC with the minimal 3-match solver of `pipeline.multiview.epipolar`, started
   for least squares by its 5-match linear solver, refined by robust (Huber) least
   squares on the inliers; the baseline's sign by cheirality.
3. Guided matching at that pose (`guided_matches`): the repeated textures the ratio
   test dropped; the pose refined again on them.
4. A general spherical essential matrix (8-point RANSAC on bearings) on the guided
   matches: a diagnostic of how far the cameras are from level (its rotation's tilt).
5. Metric scale from the floor: the dense floor-plane sweep of
   `pipeline.multiview.sweep` (when the panoramas are at hand and it correlates),
   else matched floor points: with a unit baseline, a floor point triangulated at ray
   lengths l0, l1 below both cameras satisfies s l0 (-b0z) = h0 and s l1 (-b1z) = h1
   (h the camera heights above the floor). Points on furniture at height p give
   s h / (h - p) > s, so the scale is the lowest well-populated mode of the per-point
   scales (the floor is the lowest surface), refined as their median. The sweep
   searches near that mode and the other dense ones (a periodic floor's matches one
   period off agree on a wrong scale) and keeps its best. Where view 1's
   height is not known it is not assumed: both cameras are level, so it follows from
   the pose, h1 = h0 + s cz (c the unit baseline), and the one height h0 sets the scale
   of everything (a wrong h1 would tilt the floor the two views agree on and put view
   1's camera at the wrong z).

All poses are camera-to-world in view 0's frame (conventions sections 1 and 7).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from pipeline.config import RegistrationConfig
from pipeline.errors import Pano3DError
from pipeline.multiview.epipolar import (
    cheiral_pose,
    decompose_essential,
    eight_point,
    eight_point_solver,
    epipolar_errors,
    essential_from_pose,
    ransac,
    triangulate,
    upright_linear,
    upright_three_point_solver,
    yaw_rotation,
)
from pipeline.multiview.features import guided_matches, match_features, panorama_features
from pipeline.multiview.sweep import sweep_scale

#: Floor points are taken below this latitude in both views (deg): nearer and steeper
#: rays triangulate better, and furniture tops seen that steeply are rare.
FLOOR_LAT_DEG = -15.0
#: Least angle between the two rays of a floor point (deg): less triangulates poorly.
MIN_PARALLAX_DEG = 4.0
#: Floor points' two per-view scales agree within this (log ratio).
SCALE_AGREEMENT = 0.05
#: Half width of the scale window (log) of the mode search, and share of the densest
#: window's count that a lower window needs to be taken as the floor.
SCALE_WINDOW = 0.03
SCALE_MODE_SHARE = 0.5
#: The two scales differing by more than this (log ratio) is reported.
SCALE_DISAGREE = 0.03
#: With enough matched floor points the sweep searches within this (log) of their scale.
SWEEP_AROUND = 0.06
#: Fewest inliers of the first (unguided) pose: the guided matches it leads to must
#: then reach `RegistrationConfig.min_inliers`.
INITIAL_INLIERS = 12
#: The free model's rotation this far from a pure yaw (deg) means the cameras are not level.
TILT_WARNING_DEG = 3.0


@dataclass
class Registration:
    """View 1 relative to view 0. c2w (4, 4): view 1's camera-to-world in view 0's frame
    (a yaw about +Z and the camera centre, metres)."""

    c2w: np.ndarray
    matches: int
    inliers: int  # of the upright model
    general_inliers: int  # of the 8-point model
    tilt_deg: float  # the 8-point model's rotation away from a pure yaw
    floor_points: int  # matched floor points agreeing on a metric scale
    baseline: float  # metres between the camera centres
    scale_source: str  # "floor-sweep" (dense, `pipeline.multiview.sweep`) or "floor-points"
    # in [0, 1]: min(1, inliers / 4 min_inliers) times the scale's support: the larger of
    # min(1, floor points / 4 min_floor_points) and min(1, sweep correlation / 3 min_sweep_correlation)
    confidence: float
    warnings: list[str] = field(default_factory=list)

    @property
    def yaw_deg(self) -> float:
        return math.degrees(math.atan2(self.c2w[1, 0], self.c2w[0, 0]))

    def to_dict(self) -> dict:
        return {
            "c2w": [[round(float(x), 6) for x in row] for row in self.c2w],
            "yaw_deg": round(self.yaw_deg, 4),
            "baseline_m": round(self.baseline, 4),
            "matches": self.matches,
            "inliers": self.inliers,
            "general_inliers": self.general_inliers,
            "tilt_deg": round(self.tilt_deg, 3),
            "floor_points": self.floor_points,
            "scale_source": self.scale_source,
            "confidence": round(self.confidence, 3),
            "warnings": self.warnings,
        }


def _refuse(names: tuple[str, str], why: str) -> Pano3DError:
    return Pano3DError(
        f"could not register panorama '{names[1]}' to '{names[0]}': {why}. Give the poses instead: a poses.json "
        f'in the scene folder, {{"{names[0]}": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]], "{names[1]}": '
        "its 4x4 camera-to-world in the first view's frame, metres, +Z up} (docs/conventions.md section 7)"
    )


def refine_upright(yaw: float, c: np.ndarray, b0: np.ndarray, b1: np.ndarray, scale: float) -> tuple[float, np.ndarray]:
    """Robust (Huber, `scale` radians) least squares of the two views' signed epipolar
    distances over (yaw, c); b0, b1 (N, 3) inlier bearings. Returns (yaw, unit c (3,))."""

    def residuals(p: np.ndarray) -> np.ndarray:
        cu = p[1:] / np.linalg.norm(p[1:])
        E = essential_from_pose(yaw_rotation(p[0]), cu)
        n0, n1 = b1 @ E.T, b0 @ E
        r = np.einsum("ij,ij->i", b0, n0)
        return np.concatenate([r / np.linalg.norm(n0, axis=1), r / np.linalg.norm(n1, axis=1)])

    sol = least_squares(residuals, np.concatenate([[yaw], c]), loss="huber", f_scale=scale, x_scale="jac")
    return float(sol.x[0]), sol.x[1:] / np.linalg.norm(sol.x[1:])


def floor_point_scales(
    R: np.ndarray, c: np.ndarray, b0: np.ndarray, b1: np.ndarray, h0: float, h1: float | None
) -> np.ndarray:
    """Sorted (K,) log metric lengths of the unit baseline c (3,), one per floor point
    among the inlier matches b0, b1 (N, 3) whose two views agree on it; h0, h1 camera
    heights (m), h1 None: h0 + s cz (module docstring, 5)."""
    l0, l1 = triangulate(R, c, b0, b1)
    r1 = b1 @ R.T
    lim = math.sin(math.radians(FLOOR_LAT_DEG))
    parallax = np.arccos(np.clip(np.einsum("ij,ij->i", b0, r1), -1.0, 1.0))
    below1 = l1 * -r1[:, 2]  # the floor's depth below camera 1 per unit baseline
    if h1 is None:  # s below1 = h0 + s cz
        below1, h1 = below1 - c[2], h0
    ok = (l0 > 0) & (l1 > 0) & (b0[:, 2] < lim) & (r1[:, 2] < lim) & (parallax > math.radians(MIN_PARALLAX_DEG))
    ok &= below1 > 0
    ls0 = np.log(h0 / (l0[ok] * -b0[ok, 2]))
    ls1 = np.log(h1 / below1[ok])
    agree = np.abs(ls0 - ls1) < SCALE_AGREEMENT
    return np.sort(0.5 * (ls0 + ls1)[agree])


def _window_counts(ls: np.ndarray) -> np.ndarray:
    """(K,) how many of the sorted log scales ls lie within SCALE_WINDOW of each."""
    return np.searchsorted(ls, ls + SCALE_WINDOW, "right") - np.searchsorted(ls, ls - SCALE_WINDOW, "left")


def _mode(ls: np.ndarray, centre: float) -> tuple[float, int]:
    """The median of the sorted log scales ls within SCALE_WINDOW of `centre`, refined
    once about itself: (scale, its points)."""
    near = ls[np.abs(ls - np.median(ls[np.abs(ls - centre) <= SCALE_WINDOW])) <= SCALE_WINDOW]
    return float(np.exp(np.median(near))), len(near)


def floor_scale(ls: np.ndarray) -> tuple[float | None, int]:
    """The floor's scale among the sorted log scales ls of `floor_point_scales`: points
    on furniture at height p give s h / (h - p) > s, so the lowest well-populated mode.
    Returns (scale or None, its points)."""
    if len(ls) == 0:
        return None, 0
    counts = _window_counts(ls)
    return _mode(ls, float(ls[int(np.argmax(counts >= SCALE_MODE_SHARE * counts.max()))]))


def scale_modes(ls: np.ndarray, least: int, most: int = 3) -> list[tuple[float, int]]:
    """Up to `most` clusters of the sorted log scales ls with at least `least` points
    each, densest first, more than SWEEP_AROUND apart: [(scale, points)]. A periodic
    floor (tiles, planks along the baseline) gives matches one period off that agree on
    a wrong scale, often more of them than the floor's own, so each is only a place for
    the sweep to look."""
    free = np.ones(len(ls), bool)
    modes: list[tuple[float, int]] = []
    while len(modes) < most and free.any():
        rest = ls[free]
        counts = _window_counts(rest)
        if counts.max() < least:
            break
        scale, n = _mode(rest, float(rest[int(np.argmax(counts))]))
        free &= np.abs(ls - math.log(scale)) > SWEEP_AROUND
        if n >= least:
            modes.append((scale, n))
    return modes


def _level_pose(
    yaw: float, c: np.ndarray, b0: np.ndarray, b1: np.ndarray, thr: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Refine (yaw, c) on the matches within `thr` of it, twice (re-collecting them at
    the refined pose), and fix c's sign: (R (3, 3), unit c (3,), (M,) bool inliers)."""
    inl = epipolar_errors(essential_from_pose(yaw_rotation(yaw), c), b0, b1) < thr
    for _ in range(2):
        if inl.sum() < 5:
            break
        yaw, c = refine_upright(yaw, c, b0[inl], b1[inl], thr)
        inl = epipolar_errors(essential_from_pose(yaw_rotation(yaw), c), b0, b1) < thr
    R, c = cheiral_pose([(yaw_rotation(yaw), c), (yaw_rotation(yaw), -c)], b0[inl], b1[inl])
    return R, c, inl


def _initial_pose(
    b0: np.ndarray, b1: np.ndarray, thr: float, cfg: RegistrationConfig, rng: np.random.Generator, names
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Upright RANSAC (3-match minimal solver) and refinement on matches b0, b1 (M, 3):
    (R (3, 3), unit c (3,), (M,) bool inliers)."""
    m = len(b0)
    if m < INITIAL_INLIERS:
        raise _refuse(names, f"only {m} feature matches (need {INITIAL_INLIERS}); the views share too little texture")
    E, inl = ransac(b0, b1, upright_three_point_solver, 3, thr, cfg.iterations, rng)
    if E is None or inl.sum() < INITIAL_INLIERS:
        raise _refuse(names, f"{int(inl.sum())} of {m} matches fit one level camera pair (need {INITIAL_INLIERS})")
    yaw, c = upright_linear(b0[inl], b1[inl])
    return _level_pose(yaw, c, b0, b1, thr)


def _tilt(b0: np.ndarray, b1: np.ndarray, thr: float, cfg: RegistrationConfig, rng) -> tuple[float, int]:
    """The free (8-point RANSAC) model on matches b0, b1 (M, 3): (its rotation's angle
    from a pure yaw, deg; its inliers)."""
    E8, in8 = ransac(b0, b1, eight_point_solver, 8, thr, cfg.iterations, rng)
    if E8 is None or in8.sum() < 8:
        return 0.0, int(in8.sum())
    R8, _ = cheiral_pose(decompose_essential(eight_point(b0[in8], b1[in8])), b0[in8], b1[in8])
    return math.degrees(math.acos(float(np.clip(R8[2, 2], -1.0, 1.0)))), int(in8.sum())


def _metric(
    R: np.ndarray,
    c: np.ndarray,
    b0: np.ndarray,
    b1: np.ndarray,
    h0: float,
    h1: float | None,
    cfg: RegistrationConfig,
    names,
    matches: int,
    tilt: float,
    general_inliers: int,
    sweep: Callable[[float | None], tuple[float, float]] | None = None,
) -> Registration:
    """The Registration of a level pose (R, unit c) with inlier bearings b0, b1 (M, 3).

    sweep: `sweep_scale` on the images when they are at hand, called with a scale the
    matched floor points agree on when there are enough of them (the sweep then searches
    only around it: a periodic floor, planks or tiles along the baseline, has other
    peaks) or None (it searches every baseline); (baseline m, correlation). The floor
    points' lowest mode and their other dense ones (`scale_modes`: the same periodic
    floor aliases the matches too) are each searched around, and the best correlation
    wins. The sweep's scale is used when it reaches `min_sweep_correlation`, else the
    floor points' lowest mode."""
    n_in = len(b0)
    if n_in < cfg.min_inliers:
        raise _refuse(names, f"{n_in} of {matches} matches fit one level camera pair (need {cfg.min_inliers})")
    ls = floor_point_scales(R, c, b0, b1, h0, h1)
    feature_scale, n_floor = floor_scale(ls)
    enough = feature_scale is not None and n_floor >= cfg.min_floor_points
    swept: tuple[float, float] | None = None
    n_support = n_floor  # floor points near the sweep's scale
    if sweep is not None and enough and feature_scale is not None:
        looks = [(feature_scale, n_floor)] + [
            m for m in scale_modes(ls, cfg.min_floor_points) if abs(math.log(m[0] / feature_scale)) > SWEEP_AROUND
        ]
        swept, n_support = max(((sweep(s), n) for s, n in looks), key=lambda t: t[0][1])
    elif sweep is not None:
        swept = sweep(None)
    if swept is not None and swept[1] >= cfg.min_sweep_correlation:
        scale, source = swept[0], "floor-sweep"
        support_term = min(1.0, n_support / (4.0 * cfg.min_floor_points))
        scale_term = max(support_term, min(1.0, swept[1] / (3.0 * cfg.min_sweep_correlation)))
    elif enough and feature_scale is not None:
        scale, source = feature_scale, "floor-points"
        scale_term = min(1.0, n_floor / (4.0 * cfg.min_floor_points))
    else:
        weak = "" if swept is None else f", and the floor sweep correlates only {swept[1]:.2f}"
        raise _refuse(
            names,
            f"only {n_floor} matched floor points agree on the scale (need {cfg.min_floor_points}){weak}; "
            "the floor between the cameras shows too little texture",
        )
    c2w = np.eye(4)
    c2w[:3, :3] = R
    c2w[:3, 3] = scale * c
    warnings = []
    if tilt > TILT_WARNING_DEG:
        warnings.append(
            f"the free rotation between '{names[0]}' and '{names[1]}' is {tilt:.1f} deg from level; "
            "registration assumes level panoramas (inputs.upright levels them)"
        )
    if feature_scale is not None and source == "floor-sweep" and abs(math.log(feature_scale / scale)) > SCALE_DISAGREE:
        warnings.append(
            f"the floor sweep ({scale:.3f} m) and the matched floor points ({feature_scale:.3f} m, {n_floor}) "
            "disagree on the baseline; the sweep's is used"
        )
    confidence = min(1.0, n_in / (4.0 * cfg.min_inliers)) * scale_term
    return Registration(c2w, matches, n_in, general_inliers, tilt, n_floor, float(scale), source, confidence, warnings)


def register_bearings(
    b0: np.ndarray,
    b1: np.ndarray,
    h0: float,
    h1: float | None,
    width: int,
    config: RegistrationConfig | None = None,
    names: tuple[str, str] = ("view_0", "view_1"),
    seed: int = 0,
) -> Registration:
    """Upright metric relative pose from matched bearings b0, b1 (M, 3) of two level
    panoramas of `width` pixels (sets the inlier bound) whose cameras stand h0, h1 m
    above the floor (h1 None: unknown, it follows from the pose). Raises Pano3DError
    (saying how to give poses.json) when the matches do not determine it."""
    cfg = config or RegistrationConfig()
    thr = cfg.threshold_px * 2.0 * math.pi / width
    rng = np.random.default_rng(seed)
    R, c, inl = _initial_pose(b0, b1, thr, cfg, rng, names)
    return _metric(R, c, b0[inl], b1[inl], h0, h1, cfg, names, len(b0), *_tilt(b0, b1, thr, cfg, rng))


def register_pair(
    rgb0: np.ndarray,
    rgb1: np.ndarray,
    h0: float,
    h1: float | None,
    config: RegistrationConfig | None = None,
    names: tuple[str, str] = ("view_0", "view_1"),
    seed: int = 0,
) -> Registration:
    """View 1's pose in view 0's frame from two level (H, 2H, 3) uint8 panoramas of one
    room (same size or not), their cameras h0, h1 m above the floor (h1 None: unknown,
    h0 + the pose's z, module docstring 5): unguided matches
    give a first pose, matches guided by it (`guided_matches`, twice the inlier bound)
    the final one; the floor sweep (`sweep_scale`, near the matched floor points' scale
    when there are enough) its scale, the floor points' where the sweep finds too little."""
    cfg = config or RegistrationConfig()
    f0 = panorama_features(rgb0, cfg.tile_fov, cfg.oversample, cfg.max_features_per_tile, cfg.contrast)
    f1 = panorama_features(rgb1, cfg.tile_fov, cfg.oversample, cfg.max_features_per_tile, cfg.contrast)
    b0, b1 = match_features(f0, f1, cfg.ratio, seed)
    thr = cfg.threshold_px * 2.0 * math.pi / max(rgb0.shape[1], rgb1.shape[1])
    rng = np.random.default_rng(seed)
    R, c, _ = _initial_pose(b0, b1, thr, cfg, rng, names)
    g0, g1 = guided_matches(f0, f1, R, c, 2.0 * thr, cfg.ratio)
    R, c, inl = _level_pose(math.atan2(R[1, 0], R[0, 0]), c, g0, g1, thr)
    tilt, in8 = _tilt(g0, g1, thr, cfg, rng)

    def sweep(around: float | None) -> tuple[float, float]:
        if around is None:
            return sweep_scale(rgb0, rgb1, R, c, h0, h1)
        return sweep_scale(
            rgb0, rgb1, R, c, h0, h1, (around * math.exp(-SWEEP_AROUND), around * math.exp(SWEEP_AROUND))
        )

    return _metric(R, c, g0[inl], g1[inl], h0, h1, cfg, names, len(g0), tilt, in8, sweep)
