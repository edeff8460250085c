"""3D Gaussians under an affine object transform, and real spherical harmonics
(conventions section 5).

A set of N Gaussians is described by
    means (N, 3), log_scales (N, 3), quats (N, 4) (w, x, y, z), opacity logits (N,),
    sh_dc (N, 3) and sh_rest (N, K, 3) with K = (deg+1)^2 - 1 (coefficient-major in
    memory; the PLY writer flattens it channel-major).
Covariance: Sigma = R(q) diag(exp(2 log_scale)) R(q)^T.

SH use the real basis and sign convention of the reference 3DGS rasterizer; colour
= 0.5 + sum_k c_k Y_k(d) with d the unit direction from the camera to the Gaussian.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from pipeline.geometry.transforms import matrix_to_quat, polar_rotation, quat_multiply, quat_to_matrix

SH_C0 = 0.28209479177387814
_C1 = 0.4886025119029199
_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
_C3 = (
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
)


def rgb_to_sh_dc(rgb: np.ndarray) -> np.ndarray:
    """Colour in [0, 1] -> degree-0 SH coefficient."""
    return (np.asarray(rgb) - 0.5) / SH_C0


def sh_dc_to_rgb(dc: np.ndarray) -> np.ndarray:
    return np.asarray(dc) * SH_C0 + 0.5


def sh_degree_from_rest(k: int) -> int:
    """Number of non-DC coefficients per channel (0, 3, 8, 15) -> SH degree (0..3)."""
    for deg in range(4):
        if (deg + 1) ** 2 - 1 == k:
            return deg
    raise ValueError(f"{k} higher-order SH coefficients per channel is not a degree 0-3 layout")


def sh_basis(dirs: np.ndarray, degree: int) -> np.ndarray:
    """(N, 3) unit directions -> (N, (degree+1)^2) real SH basis values, DC first."""
    d = np.asarray(dirs, dtype=np.float64)
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    out = [np.full_like(x, SH_C0)]
    if degree >= 1:
        out += [-_C1 * y, _C1 * z, -_C1 * x]
    if degree >= 2:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        out += [_C2[0] * xy, _C2[1] * yz, _C2[2] * (2 * zz - xx - yy), _C2[3] * xz, _C2[4] * (xx - yy)]
    if degree >= 3:
        out += [
            _C3[0] * y * (3 * xx - yy),
            _C3[1] * xy * z,
            _C3[2] * y * (4 * zz - xx - yy),
            _C3[3] * z * (2 * zz - 3 * xx - 3 * yy),
            _C3[4] * x * (4 * zz - xx - yy),
            _C3[5] * z * (xx - yy),
            _C3[6] * x * (xx - 3 * yy),
        ]
    return np.stack(out, axis=1)


def eval_sh(sh_dc: np.ndarray, sh_rest: np.ndarray | None, dirs: np.ndarray) -> np.ndarray:
    """Colour (N, 3) of Gaussians seen along unit directions `dirs` (N, 3), not clamped."""
    sh_dc = np.asarray(sh_dc, dtype=np.float64)
    if sh_rest is None or np.asarray(sh_rest).shape[1] == 0:
        return sh_dc * SH_C0 + 0.5
    sh_rest = np.asarray(sh_rest, dtype=np.float64)
    degree = sh_degree_from_rest(sh_rest.shape[1])
    basis = sh_basis(dirs, degree)
    coeffs = np.concatenate([sh_dc[:, None, :], sh_rest], axis=1)  # (N, (deg+1)^2, 3)
    out: np.ndarray = np.einsum("nk,nkc->nc", basis, coeffs) + 0.5
    return out


# Fixed, well-spread directions for fitting the per-band rotation matrices; any set on
# which each band's basis has full rank gives the exact matrix.
_FIT_DIRS = None


def _fit_dirs() -> np.ndarray:
    global _FIT_DIRS
    if _FIT_DIRS is None:
        n = 64
        i = np.arange(n) + 0.5
        z = 1 - 2 * i / n
        r = np.sqrt(1 - z * z)
        phi = np.pi * (1 + 5**0.5) * i
        _FIT_DIRS = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    return _FIT_DIRS


def sh_rotation_matrices(R: np.ndarray, degree: int) -> list[np.ndarray]:
    """Per band l = 1..degree, the (2l+1, 2l+1) matrix D_l with c'_l = D_l c_l.

    The rotated coefficients satisfy f'(R d) = f(d): the SH function turns with the
    Gaussian. D_l is exact (solved by least squares on a full-rank direction set,
    since each band is closed under rotation).
    """
    d = _fit_dirs()
    Y = sh_basis(d, degree)  # Y(d)
    Yr = sh_basis(d @ np.asarray(R, dtype=np.float64), degree)  # Y(R^T d), row-vector form
    mats = []
    for band in range(1, degree + 1):  # band l of the comments
        sl = slice(band * band, (band + 1) ** 2)
        # Y_l(R^T d) = M_l Y_l(d), so f(R^T e) = c . M_l Y_l(e) and c' = M_l^T c. In row
        # form Y_rows M_l^T = Yr_rows: least squares gives M_l^T directly.
        M_T, *_ = np.linalg.lstsq(Y[:, sl], Yr[:, sl], rcond=None)
        mats.append(M_T)
    return mats


def rotate_sh(sh_rest: np.ndarray, R: np.ndarray) -> np.ndarray:
    """(N, K, 3) higher-order SH coefficients rotated by (3,3) R (DC is rotation invariant)."""
    sh_rest = np.asarray(sh_rest, dtype=np.float64)
    if sh_rest.shape[1] == 0:
        return sh_rest.copy()
    degree = sh_degree_from_rest(sh_rest.shape[1])
    out = np.empty_like(sh_rest)
    for band, D in enumerate(sh_rotation_matrices(R, degree), start=1):
        sl = slice(band * band - 1, (band + 1) ** 2 - 1)
        out[:, sl, :] = np.einsum("jk,nkc->njc", D, sh_rest[:, sl, :])
    return out


@dataclass(frozen=True)
class Gaussians:
    """N 3D Gaussians in some frame (see the module docstring for fields and shapes)."""

    means: np.ndarray
    log_scales: np.ndarray
    quats: np.ndarray
    opacity_logits: np.ndarray
    sh_dc: np.ndarray
    sh_rest: np.ndarray  # (N, K, 3); K = 0 for degree 0

    def __len__(self) -> int:
        return int(self.means.shape[0])

    @property
    def degree(self) -> int:
        return sh_degree_from_rest(self.sh_rest.shape[1])

    def covariances(self) -> np.ndarray:
        """(N, 3, 3) world covariances."""
        R = quat_to_matrix(self.quats)
        s2 = np.exp(2.0 * np.asarray(self.log_scales, dtype=np.float64))
        out: np.ndarray = np.einsum("nij,nj,nkj->nik", R, s2, R)
        return out

    @staticmethod
    def concatenate(parts: list[Gaussians]) -> Gaussians:
        degrees = {p.degree for p in parts}
        if len(degrees) > 1:
            raise ValueError(f"cannot concatenate Gaussians of different SH degrees {sorted(degrees)}")
        return Gaussians(
            *(
                np.concatenate([getattr(p, f) for p in parts], axis=0)
                for f in ("means", "log_scales", "quats", "opacity_logits", "sh_dc", "sh_rest")
            )
        )


def transform_gaussians(g: Gaussians, T: np.ndarray) -> Gaussians:
    """Gaussians moved by the affine (4,4) T with linear part A = R diag(S).

    mu' = A mu + t;  Sigma' = A Sigma A^T re-decomposed into R' diag(s'^2) R'^T with
    det R' = +1 (one batched SVD of A R(q) diag(s)); SH of degree >= 1 rotate with the
    polar rotation of A; DC and opacity unchanged.
    """
    T = np.asarray(T, dtype=np.float64)
    A = T[:3, :3]
    if np.linalg.det(A) <= 0:
        raise ValueError("transform must preserve orientation (det > 0)")
    means = np.asarray(g.means, dtype=np.float64) @ A.T + T[:3, 3]
    AtA = A.T @ A
    c2 = float(np.trace(AtA)) / 3.0
    if np.allclose(AtA, c2 * np.eye(3), rtol=0, atol=1e-12 * max(c2, 1.0)):
        # Rotation times a uniform scale: no re-decomposition needed, q' = q_R * q.
        c = math.sqrt(c2)
        R = A / c
        quats = quat_multiply(matrix_to_quat(R), np.asarray(g.quats, dtype=np.float64))
        quats /= np.linalg.norm(quats, axis=1, keepdims=True)
        sh_rest = rotate_sh(g.sh_rest, R) if g.sh_rest.shape[1] else g.sh_rest.copy()
        return replace(
            g,
            means=means,
            log_scales=np.asarray(g.log_scales, dtype=np.float64) + math.log(c),
            quats=quats,
            sh_rest=sh_rest,
        )
    M = np.einsum("ij,njk->nik", A, quat_to_matrix(g.quats)) * np.exp(g.log_scales)[:, None, :]
    U, sv, _ = np.linalg.svd(M)
    # Sigma' = U diag(sv^2) U^T; flip one column where U is a reflection.
    neg = np.linalg.det(U) < 0
    U[neg, :, 2] *= -1
    quats = matrix_to_quat(U)
    log_scales = np.log(np.maximum(sv, 1e-30))
    sh_rest = rotate_sh(g.sh_rest, polar_rotation(A)) if g.sh_rest.shape[1] else g.sh_rest.copy()
    return replace(g, means=means, log_scales=log_scales, quats=quats, sh_rest=sh_rest)
