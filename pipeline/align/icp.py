"""The paper's ICP baseline (section 5, Table 1), aligner `icp`.

Given world points P of the object (the stage back-projects the crop depth inside
the mask, or without depth takes the floor prior's pseudo point cloud), sample the
asset surface to Q (local frame), normalise both by centroid and RMS radius, register Q to P with point-to-point ICP
(small_gicp, as the authors' release does) from a few yaw starts, and compose
T = [s R | t] with s = rms(P) / rms(Q). The visible surface is only part of the
object, so the scale and centre are biased: that is the baseline's known weakness,
kept on purpose.
"""

from __future__ import annotations

import math

import numpy as np
import small_gicp
import trimesh
from scipy.spatial import cKDTree

from pipeline.errors import Pano3DError
from pipeline.geometry import affine_from_rts, yaw_matrix
from pipeline.geometry.surface import sample_surface
from pipeline.geometry.transforms import yaw_of

MIN_POINTS = 30
N_SURFACE = 4000
N_DEPTH = 4000  # depth points kept per object (random subset): ICP cost, not accuracy, grows beyond
YAW_STARTS = 8


def _normalise(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    c = points.mean(axis=0)
    r = float(np.sqrt(((points - c) ** 2).sum(axis=1).mean()))
    if r <= 1e-9:
        raise Pano3DError("the depth points of this object are all at one spot; the depth is unusable here")
    return (points - c) / r, c, r


def fit_icp(P: np.ndarray, Q: np.ndarray, upright: bool = True) -> tuple[np.ndarray, dict[str, float]]:
    """T (4,4) mapping local points Q (M,3) onto world points P (N,3), and scores."""
    Pn, cP, rP = _normalise(P)
    Qn, cQ, rQ = _normalise(Q)
    best: tuple[float, np.ndarray] | None = None
    for k in range(YAW_STARTS):
        init = np.eye(4)
        init[:3, :3] = yaw_matrix(2 * math.pi * k / YAW_STARTS)
        res = small_gicp.align(
            Pn,
            Qn,
            init_T_target_source=init,
            registration_type="ICP",
            downsampling_resolution=0.02,
            max_correspondence_distance=0.5,
            max_iterations=40,
        )
        T = np.asarray(res.T_target_source)
        moved = Qn @ T[:3, :3].T + T[:3, 3]
        d, _ = cKDTree(moved).query(Pn)
        err = float((d**2).mean())
        if best is None or err < best[0]:
            best = (err, T)
    assert best is not None  # YAW_STARTS > 0
    err, Tn = best
    s = rP / rQ
    R = Tn[:3, :3]
    centre_world = cP + rP * Tn[:3, 3]  # where the asset centroid lands
    if upright:
        R = yaw_matrix(yaw_of(R))
    t = centre_world - s * R @ cQ
    T = affine_from_rts(R, t, s)
    return T, {"icp_error": err * rP * rP, "points": float(len(P))}


def align_icp(
    mesh: trimesh.Trimesh, points: np.ndarray, upright: bool, seed: int
) -> tuple[np.ndarray, dict[str, float]]:
    """T (4, 4) placing the local-frame mesh on the object's world points (N, 3), and
    scores: at most N_DEPTH of the points (a seeded random subset) against N_SURFACE
    surface samples of the mesh."""
    if len(points) < MIN_POINTS:
        raise Pano3DError(
            f"only {len(points)} depth points inside the mask (need {MIN_POINTS}); "
            "the depth map has no values on this object"
        )
    rng = np.random.default_rng(seed)
    if len(points) > N_DEPTH:
        points = points[rng.choice(len(points), N_DEPTH, replace=False)]
    Q = sample_surface(mesh, N_SURFACE, seed=seed).points
    return fit_icp(points, Q, upright=upright)
