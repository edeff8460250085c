"""Two-view geometry of spherical cameras on unit bearing vectors (pure numpy).

Frames: view 0 is the world (conventions section 1); view 1's pose is its
camera-to-world (R, c): a point X seen along the unit bearings b0 (view 0's frame) and
b1 (view 1's frame) is X = l0 b0 = c + l1 R b1 with l0, l1 > 0 (a spherical camera sees
in every direction, so cheirality is the sign of both ray lengths, not of a z depth).
Hence the epipolar constraint b0^T E b1 = 0 with E = [c]x R.

Level cameras (both upright: gravity along -Z in each) have R = Rz(yaw), so E has the
form [[a, b, e], [-b, a, f], [g, h, 0]] with
a = -cz sin, b = -cz cos, e = cy, f = -cx, g = cx sin - cy cos, h = cy sin + cx cos:
linear in six numbers, solved from five matches (`upright_linear`).
"""

from __future__ import annotations

import math

import numpy as np


def skew(v: np.ndarray) -> np.ndarray:
    """(3,) -> (3, 3) cross-product matrix: skew(v) @ w = v x w."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def essential_from_pose(R: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(3, 3) R, (3,) c (view 1's camera-to-world in view 0's frame) -> (3, 3) E = [c]x R."""
    return skew(np.asarray(c, np.float64)) @ np.asarray(R, np.float64)


def epipolar_errors(E: np.ndarray, b0: np.ndarray, b1: np.ndarray) -> np.ndarray:
    """(N,) angular distance (radians, small-angle: the sine) of each match to its
    epipolar planes, the larger of the two views'. b0, b1: (N, 3) unit bearings."""
    n0 = b1 @ E.T  # plane normals in view 0: E b1
    n1 = b0 @ E  # plane normals in view 1: E^T b0
    r = np.abs(np.einsum("ij,ij->i", b0, n0))
    with np.errstate(divide="ignore", invalid="ignore"):
        e0 = r / np.linalg.norm(n0, axis=1)
        e1 = r / np.linalg.norm(n1, axis=1)
    return np.nan_to_num(np.maximum(e0, e1), nan=np.inf)


def eight_point(b0: np.ndarray, b1: np.ndarray) -> np.ndarray:
    """General essential matrix from N >= 8 matches (N, 3) bearings: the least-squares
    null vector of b0^T E b1 = 0, projected onto essential matrices (singular values 1, 1, 0)."""
    A = np.einsum("ni,nj->nij", b0, b1).reshape(len(b0), 9)
    E = np.linalg.svd(A)[2][-1].reshape(3, 3)
    U, _, Vt = np.linalg.svd(E)
    return U @ np.diag([1.0, 1.0, 0.0]) @ Vt


def decompose_essential(E: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """The four (R (3, 3), unit c (3,)) with [c]x R proportional to E."""
    U, _, Vt = np.linalg.svd(E)
    if np.linalg.det(U) < 0:
        U = -U
    if np.linalg.det(Vt) < 0:
        Vt = -Vt
    W = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    c = U[:, 2]
    return [(U @ W @ Vt, c), (U @ W @ Vt, -c), (U @ W.T @ Vt, c), (U @ W.T @ Vt, -c)]


def triangulate(R: np.ndarray, c: np.ndarray, b0: np.ndarray, b1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Midpoint triangulation: (N,) ray lengths l0 along b0 (view 0) and l1 along b1
    (view 1) minimising |l0 b0 - (c + l1 R b1)|; baseline |c| sets their unit."""
    r1 = b1 @ R.T
    d = np.einsum("ij,ij->i", b0, r1)
    p0 = b0 @ c
    p1 = r1 @ c
    den = 1.0 - d * d
    with np.errstate(divide="ignore", invalid="ignore"):
        l0 = (p0 - d * p1) / den
        l1 = (d * p0 - p1) / den
    return np.nan_to_num(l0, nan=-1.0), np.nan_to_num(l1, nan=-1.0)


def cheiral_pose(
    candidates: list[tuple[np.ndarray, np.ndarray]], b0: np.ndarray, b1: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The candidate (R, c) that puts most matches in front of both cameras (l0, l1 > 0)."""
    counts = []
    for R, c in candidates:
        l0, l1 = triangulate(R, c, b0, b1)
        counts.append(int(np.sum((l0 > 0) & (l1 > 0))))
    return candidates[int(np.argmax(counts))]


def upright_rows(b0: np.ndarray, b1: np.ndarray) -> np.ndarray:
    """(N, 6) coefficients of (a, b, e, f, g, h) in b0^T E b1 for the level form of E."""
    x0, y0, z0 = b0.T
    x1, y1, z1 = b1.T
    return np.stack([x0 * x1 + y0 * y1, x0 * y1 - y0 * x1, x0 * z1, y0 * z1, z0 * x1, z0 * y1], axis=1)


def upright_linear(b0: np.ndarray, b1: np.ndarray) -> tuple[float, np.ndarray]:
    """Level relative pose from N >= 5 matches (N, 3) bearings: (yaw radians, unit c (3,)),
    c's sign still free (`cheiral_pose` picks it).

    The six numbers are the least-squares null vector; the horizontal baseline (e, f)
    and (g, h) give the yaw (h + i g = e^{i yaw} (cx - i cy)), which stays well posed
    when both cameras are at one height (cz = 0, where a and b vanish); cz follows from
    (a, b) at that yaw: -(b + i a) = cz e^{i yaw}.
    """
    a, b, e, f, g, h = np.linalg.svd(upright_rows(b0, b1))[2][-1]
    w = complex(-f, -e)  # cx - i cy
    z = complex(h, g) * w.conjugate()
    if abs(z) < 1e-12 * max(abs(w) ** 2, 1e-300):  # a purely vertical baseline: yaw from (a, b)
        z = complex(-b, -a)
    yaw = math.atan2(z.imag, z.real)
    cz = (complex(-b, -a) * complex(math.cos(yaw), -math.sin(yaw))).real
    c = np.array([-f, e, cz])
    return yaw, c / np.linalg.norm(c)


def yaw_rotation(yaw: float) -> np.ndarray:
    """(3, 3) rotation about +Z by `yaw` radians."""
    co, si = math.cos(yaw), math.sin(yaw)
    return np.array([[co, -si, 0.0], [si, co, 0.0], [0.0, 0.0, 1.0]])


def ransac(
    b0: np.ndarray,
    b1: np.ndarray,
    solver,
    sample: int,
    threshold: float,
    iterations: int,
    rng: np.random.Generator,
    confidence: float = 0.999,
) -> tuple[np.ndarray | None, np.ndarray]:
    """Adaptive RANSAC: (best E (3, 3) or None, (N,) bool inliers).

    solver(b0 (k, 3), b1 (k, 3)) -> list of candidate E (3, 3) for k = `sample`
    matches; inliers have `epipolar_errors` below `threshold` radians. Stops once
    `confidence` says no better sample is likely."""
    n = len(b0)
    best, best_in = None, np.zeros(n, bool)
    if n < sample:
        return best, best_in
    need, it = iterations, 0
    while it < min(need, iterations):
        it += 1
        idx = rng.choice(n, sample, replace=False)
        for E in solver(b0[idx], b1[idx]):
            inl = epipolar_errors(E, b0, b1) < threshold
            if inl.sum() > best_in.sum():
                best, best_in = E, inl
                miss = 1.0 - best_in.mean() ** sample
                need = int(math.ceil(math.log(1.0 - confidence) / math.log(miss))) if 0.0 < miss < 1.0 else 0
    return best, best_in


def eight_point_solver(b0: np.ndarray, b1: np.ndarray) -> list[np.ndarray]:
    """`eight_point` as a `ransac` solver."""
    return [eight_point(b0, b1)]


def _cross_rows(b0: np.ndarray, b1: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(T, N, 3) vectors (Rz(yaw_t) b1_n) x b0_n: c is orthogonal to all N of one yaw."""
    co, si = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    z = np.broadcast_to(b1[:, 2], (len(yaw), len(b1)))
    v = np.stack([co * b1[:, 0] - si * b1[:, 1], si * b1[:, 0] + co * b1[:, 1], z], -1)
    return np.cross(v, b0[None])


def upright_three_point(b0: np.ndarray, b1: np.ndarray) -> list[tuple[float, np.ndarray]]:
    """Minimal level relative poses from 3 matches (3, 3) bearings: [(yaw, unit c (3,))],
    up to six, c's sign free.

    b0 . (c x R b1) = c . ((R b1) x b0) = 0 for all three, so the three vectors
    w_n(yaw) = (Rz(yaw) b1_n) x b0_n are coplanar: det[w_1 w_2 w_3](yaw) = 0. Each w_n is
    linear in (cos, sin, 1), so the determinant is a trigonometric polynomial of degree
    3, known exactly from 7 samples (a DFT); its roots z = e^{i yaw} are those of a
    degree-6 polynomial on the unit circle. c is the normal of the w's.
    """
    k = np.arange(7)
    t = 2.0 * math.pi * k / 7.0
    det = np.linalg.det(_cross_rows(b0, b1, t))
    coef = np.array([np.sum(det * np.exp(-1j * m * t)) / 7.0 for m in range(3, -4, -1)])  # C_3 .. C_-3
    if np.abs(coef).max() < 1e-15:
        return []
    roots = np.roots(coef)
    yaws = np.angle(roots[np.abs(np.abs(roots) - 1.0) < 1e-3])
    out = []
    for yaw, w in zip(yaws, _cross_rows(b0, b1, yaws), strict=True):
        c = np.linalg.svd(w)[2][-1]
        out.append((float(yaw), c))
    return out


def upright_three_point_solver(b0: np.ndarray, b1: np.ndarray) -> list[np.ndarray]:
    """`upright_three_point` as a `ransac` solver (E = [c]x Rz(yaw) per root)."""
    return [essential_from_pose(yaw_rotation(y), c) for y, c in upright_three_point(b0, b1)]
