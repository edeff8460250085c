"""Rigid and affine transforms, quaternions, SE(3) and the pose chain (conventions section 4).

Object transforms are affine: T = [R | t] * diag(sx, sy, sz, 1), the anisotropic scale
acting on the asset's own axes before rotation and translation. Quaternions are
(w, x, y, z), unit, with w >= 0 on output. Poses are camera-to-world (c2w).
"""

from __future__ import annotations

import math

import numpy as np


def affine_from_rts(R: np.ndarray, t: np.ndarray, s: float | np.ndarray) -> np.ndarray:
    """(3,3) rotation, (3,) translation, scalar or (3,) scale -> (4,4) T = [R|t] diag(s, 1)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64) * np.broadcast_to(np.asarray(s, dtype=np.float64), (3,))[None, :]
    T[:3, 3] = t
    return T


def decompose_affine(T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(4,4) T = [R|t] diag(s, 1) -> R (3,3) with det +1, t (3,), s (3,).

    The scale of each local axis is the norm of its column. A reflection (det < 0),
    which no generator should produce, is carried by a negative sz.
    """
    A = np.asarray(T, dtype=np.float64)[:3, :3]
    s = np.linalg.norm(A, axis=0)
    if np.any(s <= 0):
        raise ValueError("transform has a zero scale axis")
    R = A / s[None, :]
    if np.linalg.det(R) < 0:
        s[2] = -s[2]
        R[:, 2] = -R[:, 2]
    # Shear (non-orthogonal columns) cannot be represented; return the nearest rotation.
    U, _, Vt = np.linalg.svd(R)
    R = U @ Vt
    return R, np.asarray(T, dtype=np.float64)[:3, 3].copy(), s


def polar_rotation(A: np.ndarray) -> np.ndarray:
    """Rotation part of the polar decomposition of a (3,3) linear map with det > 0."""
    U, _, Vt = np.linalg.svd(np.asarray(A, dtype=np.float64))
    R: np.ndarray = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] = -U[:, -1]
        R = U @ Vt
    return R


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (w, x, y, z), normalised here -> (..., 3, 3) rotation matrices."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    out = np.empty(q.shape[:-1] + (3, 3))
    out[..., 0, 0] = 1 - 2 * (y * y + z * z)
    out[..., 0, 1] = 2 * (x * y - w * z)
    out[..., 0, 2] = 2 * (x * z + w * y)
    out[..., 1, 0] = 2 * (x * y + w * z)
    out[..., 1, 1] = 1 - 2 * (x * x + z * z)
    out[..., 1, 2] = 2 * (y * z - w * x)
    out[..., 2, 0] = 2 * (x * z - w * y)
    out[..., 2, 1] = 2 * (y * z + w * x)
    out[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions (w, x, y, z), w >= 0.

    Uses the largest of the four squared components for numerical stability
    (Shepperd's method), vectorised over the batch.
    """
    R = np.asarray(R, dtype=np.float64)
    m = R.reshape(-1, 3, 3)
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    cand = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1)
    k = np.argmax(cand, axis=1)
    q = np.empty((m.shape[0], 4))
    r = np.sqrt(np.maximum(1.0 + 2.0 * cand[np.arange(len(k)), k] - tr, 1e-300))
    # Branch per largest component; each row takes exactly one branch.
    s = 0.5 / r
    i = k == 0
    q[i] = np.stack(
        [
            0.5 * r[i],
            (m[i, 2, 1] - m[i, 1, 2]) * s[i],
            (m[i, 0, 2] - m[i, 2, 0]) * s[i],
            (m[i, 1, 0] - m[i, 0, 1]) * s[i],
        ],
        axis=1,
    )
    i = k == 1
    q[i] = np.stack(
        [
            (m[i, 2, 1] - m[i, 1, 2]) * s[i],
            0.5 * r[i],
            (m[i, 0, 1] + m[i, 1, 0]) * s[i],
            (m[i, 0, 2] + m[i, 2, 0]) * s[i],
        ],
        axis=1,
    )
    i = k == 2
    q[i] = np.stack(
        [
            (m[i, 0, 2] - m[i, 2, 0]) * s[i],
            (m[i, 0, 1] + m[i, 1, 0]) * s[i],
            0.5 * r[i],
            (m[i, 1, 2] + m[i, 2, 1]) * s[i],
        ],
        axis=1,
    )
    i = k == 3
    q[i] = np.stack(
        [
            (m[i, 1, 0] - m[i, 0, 1]) * s[i],
            (m[i, 0, 2] + m[i, 2, 0]) * s[i],
            (m[i, 1, 2] + m[i, 2, 1]) * s[i],
            0.5 * r[i],
        ],
        axis=1,
    )
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1
    return q.reshape(R.shape[:-2] + (4,))


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of (..., 4) (w, x, y, z) quaternions (rotation b first, then a)."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def yaw_matrix(yaw: float) -> np.ndarray:
    """(3,3) rotation by `yaw` radians about world +Z (counter-clockwise seen from above)."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def euler_zyx(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll), radians."""
    cy, sy = math.cos(pitch), math.sin(pitch)
    cx, sx = math.cos(roll), math.sin(roll)
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    out: np.ndarray = yaw_matrix(yaw) @ Ry @ Rx
    return out


def yaw_of(R: np.ndarray) -> float:
    """Yaw (radians) of the yaw-only rotation closest to R in the Frobenius sense."""
    R = np.asarray(R, dtype=np.float64)
    return math.atan2(R[1, 0] - R[0, 1], R[0, 0] + R[1, 1])


def upright(T: np.ndarray) -> np.ndarray:
    """Upright (yaw-only) projection of an affine T: keep t and per-axis scale, R -> nearest yaw."""
    R, t, s = decompose_affine(T)
    return affine_from_rts(yaw_matrix(yaw_of(R)), t, s)


# --- SE(3) -----------------------------------------------------------------------------


def se3_inverse(P: np.ndarray) -> np.ndarray:
    """Inverse of (..., 4, 4) rigid transforms, exact (R^T, -R^T t)."""
    P = np.asarray(P, dtype=np.float64)
    R = P[..., :3, :3]
    t = P[..., :3, 3]
    out = np.zeros_like(P)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def _hat(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Axis-angle (3,) -> (3,3) rotation (Rodrigues)."""
    w = np.asarray(w, dtype=np.float64)
    th = float(np.linalg.norm(w))
    W = _hat(w)
    if th < 1e-8:
        out: np.ndarray = np.eye(3) + W + 0.5 * W @ W
        return out
    out = np.eye(3) + math.sin(th) / th * W + (1 - math.cos(th)) / th**2 * W @ W
    return out


def so3_log(R: np.ndarray) -> np.ndarray:
    """(3,3) rotation -> axis-angle (3,), angle in [0, pi]."""
    R = np.asarray(R, dtype=np.float64)
    c = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    th = math.acos(c)
    if th < 1e-8:
        return np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
    if math.pi - th < 1e-6:
        # Near pi the antisymmetric part vanishes; read the axis from the symmetric part.
        B = (R + np.eye(3)) / 2.0
        axis = np.sqrt(np.maximum(np.diag(B), 0.0))
        k = int(np.argmax(axis))
        axis[k] = math.sqrt(max(B[k, k], 0.0))
        for j in range(3):
            if j != k:
                axis[j] = B[k, j] / axis[k]
        axis /= np.linalg.norm(axis)
        return th * axis
    return th / (2 * math.sin(th)) * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])


def _left_jacobian(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    W = _hat(w)
    if th < 1e-8:
        out: np.ndarray = np.eye(3) + 0.5 * W + W @ W / 6.0
        return out
    out = np.eye(3) + (1 - math.cos(th)) / th**2 * W + (th - math.sin(th)) / th**3 * W @ W
    return out


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Twist xi = (v, w) (6,), v translational, w rotational -> (4,4) rigid transform."""
    xi = np.asarray(xi, dtype=np.float64)
    v, w = xi[:3], xi[3:]
    P = np.eye(4)
    P[:3, :3] = so3_exp(w)
    P[:3, 3] = _left_jacobian(w) @ v
    return P


def se3_log(P: np.ndarray) -> np.ndarray:
    """(4,4) rigid transform -> twist (v, w) (6,), the inverse of `se3_exp`."""
    P = np.asarray(P, dtype=np.float64)
    w = so3_log(P[:3, :3])
    v = np.linalg.solve(_left_jacobian(w), P[:3, 3])
    return np.concatenate([v, w])


# --- pose chaining ---------------------------------------------------------------------


def local_to_world(
    P_ref_local: np.ndarray, P_pred: np.ndarray, P_crop_world: np.ndarray, scale: float | np.ndarray
) -> np.ndarray:
    """Object transform T (local -> world) from the alignment network's pose predictions.

    Args:
        P_ref_local: (4,4) c2w pose of reference render 1 in the (scaled) asset local
            frame, or (V,4,4) all reference poses (the first is used).
        P_pred: (V+1,4,4) c2w poses predicted by the network in its own frame; index 0 is
            the crop camera, index 1 reference render 1.
        P_crop_world: (4,4) c2w pose of the crop camera in the world frame.
        scale: scalar or (3,) predicted anisotropic scale S.

    Returns:
        (4,4) T = P_0^W inv(P_0^L) diag(S, 1), where P_0^L = P_1^L inv(P^_1) P^_0.
        The network frame cancels out, so any rigid choice of it gives the same T.
    """
    P_ref_local = np.asarray(P_ref_local, dtype=np.float64)
    if P_ref_local.ndim == 3:
        P_ref_local = P_ref_local[0]
    P_pred = np.asarray(P_pred, dtype=np.float64)
    if P_pred.shape[0] < 2:
        raise ValueError("P_pred needs the crop pose (index 0) and at least reference pose 1 (index 1)")
    P0_local = P_ref_local @ se3_inverse(P_pred[1]) @ P_pred[0]
    S = np.eye(4)
    S[:3, :3] = np.diag(np.broadcast_to(np.asarray(scale, dtype=np.float64), (3,)))
    out: np.ndarray = np.asarray(P_crop_world, dtype=np.float64) @ se3_inverse(P0_local) @ S
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(4,4) affine T applied to (N,3) points -> (N,3)."""
    T = np.asarray(T, dtype=np.float64)
    out: np.ndarray = np.asarray(points, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]
    return out
