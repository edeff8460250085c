"""The 9-d pose encoding absT_quaR_FoV (vggt_spec.md section 3.3) in torch, batched.

enc = [t (3): translation of the world-to-camera extrinsic [R | t] (OpenCV axes),
       q (4): quaternion of R, scalar last (x, y, z, w), w >= 0 for encodings we make,
       FoV_h, FoV_w (radians)].
Encodings the network predicts may carry an un-normalised quaternion; `quat_to_matrix`
turns any non-zero one into a rotation.
"""

from __future__ import annotations

import math

import numpy as np
import torch


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """[..., 4] (x, y, z, w), any non-zero norm -> [..., 3, 3] rotation."""
    x, y, z, w = q.unbind(-1)
    s = 2.0 / (q * q).sum(-1).clamp(min=1e-12)
    rows = [
        1 - s * (y * y + z * z),
        s * (x * y - z * w),
        s * (x * z + y * w),
        s * (x * y + z * w),
        1 - s * (x * x + z * z),
        s * (y * z - x * w),
        s * (x * z - y * w),
        s * (y * z + x * w),
        1 - s * (x * x + y * y),
    ]
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


def matrix_to_quat(R: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] rotation -> [..., 4] unit quaternion (x, y, z, w) with w >= 0.

    Of the four ways to solve for the quaternion the best-conditioned one is used (the
    component of largest magnitude is the divisor), so rotations near 180 deg are exact.
    """
    m = R
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    twice = (
        torch.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], dim=-1)
        .clamp(min=1e-12)
        .sqrt()
    )  # 2|w|, 2|x|, 2|y|, 2|z| (finite gradients at 0)
    # Candidate (w, x, y, z) from each divisor, rows: divide by w, x, y, z.
    cand = torch.stack(
        [
            torch.stack([twice[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01], dim=-1),
            torch.stack([m21 - m12, twice[..., 1] ** 2, m10 + m01, m02 + m20], dim=-1),
            torch.stack([m02 - m20, m10 + m01, twice[..., 2] ** 2, m12 + m21], dim=-1),
            torch.stack([m10 - m01, m20 + m02, m21 + m12, twice[..., 3] ** 2], dim=-1),
        ],
        dim=-2,
    ) / (2 * twice[..., None].clamp(min=1e-12))
    best = twice.argmax(dim=-1)
    wxyz = torch.gather(cand, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    wxyz = wxyz / wxyz.norm(dim=-1, keepdim=True)
    xyzw = torch.cat([wxyz[..., 1:], wxyz[..., :1]], dim=-1)
    return torch.where(xyzw[..., 3:] < 0, -xyzw, xyzw)


def invert_rigid(M: torch.Tensor) -> torch.Tensor:
    """[..., 4, 4] rigid transform -> its inverse."""
    R, t = M[..., :3, :3], M[..., :3, 3:]
    out = torch.zeros_like(M)
    out[..., :3, :3] = R.transpose(-1, -2)
    out[..., :3, 3:] = -R.transpose(-1, -2) @ t
    out[..., 3, 3] = 1
    return out


def encode(w2c: torch.Tensor, fov: torch.Tensor) -> torch.Tensor:
    """w2c [..., 4, 4] (or [..., 3, 4]) extrinsic, fov [..., 2] (FoV_h, FoV_w radians) -> [..., 9]."""
    return torch.cat([w2c[..., :3, 3], matrix_to_quat(w2c[..., :3, :3]), fov], dim=-1)


def decode_c2w(enc: torch.Tensor) -> torch.Tensor:
    """[..., >= 7] encoding -> [..., 4, 4] camera-to-world pose (the inverse of [R(q) | t])."""
    w2c = torch.zeros(*enc.shape[:-1], 4, 4, dtype=enc.dtype, device=enc.device)
    w2c[..., :3, :3] = quat_to_matrix(enc[..., 3:7])
    w2c[..., :3, 3] = enc[..., :3]
    w2c[..., 3, 3] = 1
    return invert_rigid(w2c)


def camera_fov(K: np.ndarray, width: int, height: int) -> tuple[float, float]:
    """(FoV_h, FoV_w) in radians of a pinhole camera with pixel intrinsics K (3, 3) of a width x height image."""
    return 2.0 * math.atan(height / 2.0 / float(K[1, 1])), 2.0 * math.atan(width / 2.0 / float(K[0, 0]))
