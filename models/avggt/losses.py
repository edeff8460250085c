"""Training losses of Alignment-VGGT.

L = L_cam + L_scale + lambda_PGD L_PGD + lambda_CD L_CD, with lambda_PGD = 1.0 and
lambda_CD = 0.1 (paper section 4, implementation details).

- L_cam, VGGT's camera loss (vggt_spec.md 5.1) on every frame's pose encoding and
  every refinement iteration, iteration i of n weighted gamma^(n-1-i), gamma = 0.6,
  divided by n: L1 on the translation (clamped at 100), L1 on the quaternion and
  0.5 x L1 on the FoV. Why: the network predicts poses in its own frame and the
  decode chains the crop's and the first render's, so those must be right, and the
  other renders' poses (known exactly) are free extra supervision of the same frame,
  as in VGGT. The quaternion is made unit and sign-aligned to the target first (the
  paper's PGD treatment), so q and -q cost the same.
- L_scale: L1 of the crop frame's scale (the one T uses) against S*, weighted per
  iteration like L_cam. Why: the scale head's own term of the paper's L_PGD.
- L_PGD (paper): on the decoded T of the last iteration against the label (R*, t*,
  S*): L1 of the unit, sign-aligned quaternion of R, L1 of t (metres), L1 of diag S.
  Why: it supervises what the product uses, through the pose chaining, so errors of
  the two chained poses that cancel in T cost nothing.
- L_CD (paper): bidirectional squared Chamfer between the asset's surface points placed
  by the predicted T and the ground-truth surface. Why: it measures the placement the
  way the benchmark does and keeps a symmetric shape's equivalent poses cheap.
- Not used: the paper's L_MASK (silhouette of the placed asset against the instance
  mask), which needs a differentiable render per sample and step; the C2F refiner
  that would also use it is not part of this model.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from models.avggt.decode import decode_transform, split_transform
from models.avggt.pose_encoding import matrix_to_quat

GAMMA = 0.6
LAMBDA_PGD = 1.0
LAMBDA_CD = 0.1
FOV_WEIGHT = 0.5
T_CLAMP = 100.0


def aligned_quaternion_l1(q: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean elementwise |unit(q) s - target|, s = sign(<q, target>): [..., 4] -> scalar."""
    q = q / q.norm(dim=-1, keepdim=True).clamp(min=1e-8)
    sign = torch.where((q * target).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(q.dtype)
    return (q * sign - target).abs().mean()


def chamfer(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Bidirectional squared Chamfer of point sets [B, N, 3] and [B, M, 3], mean over B."""
    d = torch.cdist(a, b).square()
    return (d.min(dim=2).values.mean(1) + d.min(dim=1).values.mean(1)).mean()


@dataclass
class Targets:
    """poses [B, S, 9] and scale [B, 3] (decode.target_encodings), T [B, 4, 4],
    crop_c2w [B, 4, 4], render_c2w [B, V, 4, 4], asset_points [B, P, 3] (local),
    gt_points [B, P, 3] (world)."""

    poses: torch.Tensor
    scale: torch.Tensor
    T: torch.Tensor
    crop_c2w: torch.Tensor
    render_c2w: torch.Tensor
    asset_points: torch.Tensor
    gt_points: torch.Tensor


def _weights(n: int) -> list[float]:
    return [GAMMA ** (n - 1 - i) / n for i in range(n)]


def losses(pose_list: list[torch.Tensor], scale_list: list[torch.Tensor], y: Targets) -> dict[str, torch.Tensor]:
    """The terms and their weighted sum ("loss"), each a scalar tensor."""
    weights = _weights(len(pose_list))
    cam = sum(
        w
        * (
            (p[..., :3] - y.poses[..., :3]).abs().clamp(max=T_CLAMP).mean()
            + aligned_quaternion_l1(p[..., 3:7], y.poses[..., 3:7])
            + FOV_WEIGHT * (p[..., 7:9] - y.poses[..., 7:9]).abs().mean()
        )
        for w, p in zip(weights, pose_list)
    )
    scale = sum(w * (s[:, 0] - y.scale).abs().mean() for w, s in zip(weights, scale_list)) if scale_list else 0.0
    S_hat = scale_list[-1][:, 0] if scale_list else torch.ones_like(y.scale)
    T_hat = decode_transform(pose_list[-1], S_hat, y.crop_c2w, y.render_c2w)
    rigid_hat, _ = split_transform(T_hat)
    rigid, _ = split_transform(y.T)
    pgd = (
        aligned_quaternion_l1(matrix_to_quat(rigid_hat[:, :3, :3]), matrix_to_quat(rigid[:, :3, :3]))
        + (T_hat[:, :3, 3] - y.T[:, :3, 3]).abs().mean()
        + (S_hat - y.scale).abs().mean()
    )
    placed = y.asset_points @ T_hat[:, :3, :3].transpose(1, 2) + T_hat[:, None, :3, 3]
    cd = chamfer(placed, y.gt_points)
    total = cam + scale + LAMBDA_PGD * pgd + LAMBDA_CD * cd
    as_t = lambda v: v if torch.is_tensor(v) else torch.tensor(v)  # noqa: E731
    return {"loss": total, "cam": as_t(cam), "scale": as_t(scale), "pgd": pgd, "cd": cd}


@torch.no_grad()
def placement_errors(T_hat: torch.Tensor, T: torch.Tensor, asset_points: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per object [B]: rotation error (degrees), centre error (metres), mean relative
    scale error, and mean distance of the asset's points under T^ and T (metres)."""
    r_hat, s_hat = split_transform(T_hat)
    r, s = split_transform(T)
    rel = r_hat[:, :3, :3].transpose(1, 2) @ r[:, :3, :3]
    cos = ((rel.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1)
    a = asset_points @ T_hat[:, :3, :3].transpose(1, 2) + T_hat[:, None, :3, 3]
    b = asset_points @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]
    return {
        "rot_deg": torch.rad2deg(torch.arccos(cos)),
        "centre_m": (T_hat[:, :3, 3] - T[:, :3, 3]).norm(dim=-1),
        "scale_rel": ((s_hat - s).abs() / s).mean(-1),
        "points_m": (a - b).norm(dim=-1).mean(-1),
    }
