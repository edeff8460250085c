"""Initial placements for the aligners: yaws, and the box each yaw implies.

A placement hypothesis is an upright T = [R(yaw) | t] diag(s, s, s). For a yaw, the
object's visible surface points (measured depth or the depth prior's pseudo cloud),
seen in the object's axes, bound its box from inside; the scale is the tightest of
those bounds (visible extent / asset extent, per axis), and the box is slid away
from the camera on every axis where the camera sees only its near side (the hidden
part of an object is behind what is visible). A known bottom height pins the box's
bottom.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import trimesh

from pipeline.geometry import affine_from_rts, decompose_affine, yaw_matrix

#: Robust extent of the visible points: these percentiles, not min / max (edge outliers).
LO_PCT, HI_PCT = 2.0, 98.0
#: Asset axes thinner than this share of the largest side do not bound the scale (a
#: rug's thickness says nothing about its size).
THIN = 0.15


def local_extents(mesh: trimesh.Trimesh) -> np.ndarray:
    """(3,) bounding-box sides of a local-frame mesh (largest side 1)."""
    return np.asarray(mesh.bounds[1] - mesh.bounds[0], dtype=np.float64)


def uniform_yaws(count: int) -> np.ndarray:
    """(count,) yaws (radians) evenly spaced over the full turn, from 0."""
    return 2.0 * math.pi * np.arange(count) / count


def visible_scale(points: np.ndarray, yaw: float, extents: np.ndarray) -> float:
    """Uniform scale at which the asset's box (sides `extents`) just holds the points'
    robust extent along its thickest-bounding axis, at this yaw."""
    q = points @ yaw_matrix(yaw)  # rows: R^T p, the points in the object's axes
    span = np.percentile(q, HI_PCT, axis=0) - np.percentile(q, LO_PCT, axis=0)
    usable = extents >= THIN * extents.max()
    return float(np.max(span[usable] / extents[usable]))


def box_placement(
    points: np.ndarray, yaw: float, extents: np.ndarray, scale: float, bottom_z: float | None = None
) -> np.ndarray:
    """(4, 4) T of the asset's box (sides `extents`, centred) at `yaw` and uniform `scale`,
    placed behind its visible points (N, 3) as seen from the camera at the origin.

    Per object axis: when the camera lies below the points' range, the box starts at
    the near end of the range and extends away; above it, it ends at the far end; in
    between, it is centred on the range. bottom_z, when given, fixes the box's bottom.
    """
    R = yaw_matrix(yaw)
    q = points @ R
    lo, hi = np.percentile(q, LO_PCT, axis=0), np.percentile(q, HI_PCT, axis=0)
    L = scale * extents
    c = np.where(lo > 0, lo + L / 2, np.where(hi < 0, hi - L / 2, (lo + hi) / 2))
    if bottom_z is not None:
        c[2] = bottom_z + L[2] / 2
    return affine_from_rts(R, R @ c, scale)


def turned(T: np.ndarray, yaws: Sequence[float]) -> list[np.ndarray]:
    """(4, 4) placements with T's translation and per-axis scale at each of `yaws`: a
    prediction whose position and size are usable but whose heading is not (A-VGGT's,
    docs/avggt.md) put on every yaw hypothesis."""
    _, t, s = decompose_affine(T)
    return [affine_from_rts(yaw_matrix(y), t, s) for y in yaws]
