"""The aligners' objective: how well B placements of one asset explain an AlignTarget.

Terms, each (B,) and dimensionless (lengths over the target's `scale_m`):

- mask: the paper's L_MASK = mean (M - M^)^2 + 1 - IoU(M, M^) of the soft silhouette,
  over the pixels where the silhouette may be compared;
- chamfer: single-directional Chamfer from the target's points to the placed
  surface (the paper's L_CD^si), squared distances (split along and across the
  nearest sample's normal) capped so outliers stay bounded;
- depth: mean |z^ - z| (less a few centimetres of slack, capped) of the soft depth
  against the measured depth drawn the same way (target.front_depth), at pixels inside
  the mask (render and compare: the surface must sit where the depth says);
- bottom: (lowest placed point - known bottom height)^2 (floor or support contact);
- contact: Chamfer from the prior's contact points to the placed surface;
- shape: spread of the log scales about their mean (keep the asset's proportions
  unless the data says otherwise), up to 10 x stiffer on thin axes, whose scale the
  views hardly show (a rug's or a screen's thickness);
- size: (log placed height - log typical height)^2 of the label's size prior;
- photo: mean |colour^ - colour| inside the mask (the OPT baseline's photometric term).

The total is the weighted sum; weights of 0 skip a term's computation.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np
import torch
from scipy.spatial import cKDTree

from pipeline.align.target import AlignTarget
from pipeline.render.lighting import HEADLIGHT
from pipeline.render.soft import SoftPose, SurfaceSamples, soft_render

#: Squared-distance cap of the Chamfer terms, in units of the object size.
CHAMFER_CAP = 0.5
#: Weight of the across-the-normal part of a point-to-sample distance (surface_chamfer).
TANGENTIAL = 0.1
#: Depth residual cap, in units of the object size.
DEPTH_CAP = 0.5
#: Depth residuals below this (m) are free: the soft depth is a front envelope, a few
#: centimetres nearer than the surface on slanted faces (see target.front_depth).
DEPTH_SLACK = 0.03


@dataclass(frozen=True)
class Weights:
    """Weight of each objective term (module docstring); 0 switches a term off."""

    mask: float = 1.0
    chamfer: float = 1.0
    depth: float = 1.0
    bottom: float = 1.0
    contact: float = 1.0
    shape: float = 0.02
    size: float = 0.0
    photo: float = 0.0


def thinness(extents: np.ndarray, device: torch.device | str = "cpu") -> torch.Tensor:
    """(3,) per-axis weight of the shape term: largest side / side, at most 10."""
    e = np.asarray(extents, dtype=np.float64)
    return torch.as_tensor(e.max() / np.maximum(e, 0.1 * e.max()), dtype=torch.float32, device=device)


def soft_iou(silhouette: torch.Tensor, mask: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """(B,) soft IoU of silhouettes (B, h, w) with a mask (h, w), over valid (h, w) pixels."""
    inter = (silhouette * mask * valid).sum((-1, -2))
    union = ((silhouette + mask - silhouette * mask) * valid).sum((-1, -2))
    return inter / union.clamp_min(1e-6)


def mask_loss(silhouette: torch.Tensor, mask: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """(B,) the paper's L_MASK = ||M - M^||^2 (mean over valid pixels) + 1 - IoU."""
    l2 = (((silhouette - mask) ** 2) * valid).sum((-1, -2)) / valid.sum().clamp_min(1.0)
    return l2 + 1.0 - soft_iou(silhouette, mask, valid)


def nearest(points: torch.Tensor, others: torch.Tensor) -> torch.Tensor:
    """(B, N) index of the nearest of others (B, M, 3) to each of points (B, N, 3). Which
    point is nearest is not differentiated, only the distances to it (`gather_rows`)."""
    with torch.no_grad():
        if points.device.type != "cpu":  # all pairs at once is what a GPU does fast
            return torch.cdist(points, others).argmin(dim=-1)
        # On the CPU a k-d tree of each batch member's others is 3-10x faster than the
        # (N, M) distances for the align stage's sizes (hundreds to thousands of points).
        p, o = points.detach().numpy(), others.detach().numpy()
        index = [cKDTree(o[b]).query(p[b])[1] for b in range(len(p))]
        return torch.as_tensor(np.stack(index) if index else np.zeros((0, p.shape[1])), dtype=torch.long)


def gather_rows(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """(B, N, C) rows of x (B, M, C) at index (B, N)."""
    return torch.gather(x, 1, index[..., None].expand(-1, -1, x.shape[-1]))


def split_distance(offset: torch.Tensor, normal: torch.Tensor, tangential: float) -> torch.Tensor:
    """(B, N) squared length of offsets (B, N, 3) from surface samples with unit normals
    (B, N, 3), the part across the normal weighted `tangential`: the samples are some
    centimetres apart, and a plain nearest-sample distance would reward shrinking the
    object (denser samples) and never reach zero between two sample sets."""
    along = (offset * normal).sum(-1) ** 2
    across = (offset * offset).sum(-1) - along
    return along + tangential * across


def surface_chamfer(points: torch.Tensor, surface: torch.Tensor, normals: torch.Tensor, cap: float) -> torch.Tensor:
    """(B,) mean over points (N, 3) of the capped squared distance (`split_distance`,
    across part weighted TANGENTIAL) to the nearest sample of the surface sampled by
    points (B, M, 3) with unit normals (B, M, 3)."""
    index = nearest(points[None].expand(surface.shape[0], -1, -1), surface)
    diff = points[None] - gather_rows(surface, index)
    return split_distance(diff, gather_rows(normals, index), TANGENTIAL).clamp_max(cap).mean(dim=-1)


def place(pose: SoftPose, points: torch.Tensor) -> torch.Tensor:
    """(B, N, 3) world positions of local points (N, 3) under each pose."""
    T = pose.matrix()
    return points @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]


def place_normals(pose: SoftPose, normals: torch.Tensor) -> torch.Tensor:
    """(B, N, 3) world unit normals of local unit normals (N, 3) under each pose: they
    transform with the inverse transpose, R diag(1 / s)."""
    n = (normals[None] / torch.exp(pose.log_scale)[:, None, :]) @ pose.rotation().transpose(1, 2)
    return n / torch.linalg.norm(n, dim=-1, keepdim=True).clamp_min(1e-12)


def placed_points(samples: SurfaceSamples, pose: SoftPose, stride: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, M, 3) world positions and unit normals of every `stride`-th sample under each pose."""
    return place(pose, samples.points[::stride]), place_normals(pose, samples.normals[::stride])


@dataclass
class Terms:
    """Each term (B,) and the weighted total (B,); iou (B,) for reports."""

    total: torch.Tensor
    iou: torch.Tensor
    values: dict[str, torch.Tensor]

    def detached(self) -> Terms:
        return Terms(self.total.detach(), self.iou.detach(), {k: v.detach() for k, v in self.values.items()})

    def where(self, mask: torch.Tensor, other: Terms) -> Terms:
        """Per hypothesis: `other`'s terms where mask (B,) is true, these elsewhere."""
        return Terms(
            torch.where(mask, other.total, self.total),
            torch.where(mask, other.iou, self.iou),
            {k: torch.where(mask, other.values[k], v) for k, v in self.values.items()},
        )

    def row(self, b: int) -> dict[str, float]:
        """Hypothesis b's terms as plain floats."""
        return {"loss": float(self.total[b]), "mask_iou": float(self.iou[b])} | {
            k: float(v[b]) for k, v in self.values.items()
        }


def evaluate(
    samples: SurfaceSamples,
    extents: np.ndarray,
    pose: SoftPose,
    target: AlignTarget,
    weights: Weights,
    chamfer_stride: int = 2,
) -> Terms:
    """Objective terms of B placements (pose) of the sampled asset, whose local
    bounding box has sides `extents` (3,), against the target; the Chamfer terms use
    every `chamfer_stride`-th sample."""
    # Colour is only compared by the photometric term; unlit splatting is cheaper.
    render = soft_render(samples, pose, target.camera, light=HEADLIGHT if weights.photo else None)
    r2 = target.scale_m**2
    values: dict[str, torch.Tensor] = {}
    iou = soft_iou(render.silhouette, target.mask, target.valid)
    if weights.mask:
        values["mask"] = mask_loss(render.silhouette, target.mask, target.valid)
    need_points = (weights.chamfer and target.points is not None) or weights.bottom or weights.contact
    placed = placed_points(samples, pose, chamfer_stride) if need_points else None
    if placed is not None and weights.chamfer and target.points is not None:
        values["chamfer"] = surface_chamfer(target.points, *placed, CHAMFER_CAP * r2) / r2
    if weights.depth and target.depth is not None:
        inside = (target.depth > 0).float() * render.silhouette.detach()
        err = ((render.depth - target.depth).abs() - DEPTH_SLACK).clamp(0.0, DEPTH_CAP * target.scale_m)
        err = err / target.scale_m
        values["depth"] = (err * inside).sum((-1, -2)) / inside.sum((-1, -2)).clamp_min(1.0)
    if placed is not None and weights.bottom and target.bottom_z is not None:
        values["bottom"] = (placed[0][..., 2].amin(dim=-1) - target.bottom_z) ** 2 / r2
    if placed is not None and weights.contact and target.contacts is not None:
        values["contact"] = surface_chamfer(target.contacts, *placed, CHAMFER_CAP * r2) / r2
    log_s = pose.log_scale
    if weights.shape:
        values["shape"] = (((log_s - log_s.mean(dim=1, keepdim=True)) ** 2) * thinness(extents, log_s.device)).sum(
            dim=1
        )
    if weights.size and target.size_prior is not None:
        log_height = log_s[:, 2] + math.log(max(float(extents[2]), 1e-3))
        values["size"] = (log_height - math.log(float(target.size_prior[2]))) ** 2
    if weights.photo:
        m = target.mask * target.valid
        values["photo"] = ((render.color - target.image).abs().mean(-1) * m).sum((-1, -2)) / m.sum().clamp_min(1.0)
    w = {f.name: getattr(weights, f.name) for f in fields(weights)}
    total = sum(w[k] * v for k, v in values.items())
    return Terms(total, iou, values)


def evaluate_views(
    samples: SurfaceSamples,
    extents: np.ndarray,
    pose: SoftPose,
    targets: AlignTarget | Sequence[AlignTarget],
    weights: Weights,
) -> Terms:
    """`evaluate` of one target, or the objective summed over several targets of one
    object (its views from several panoramas, all in one world frame: issue 24) with
    the mask IoU their mean: a view where the object is hidden or cut off weighs as one
    view among others. One target gives `evaluate`'s Terms themselves."""
    if isinstance(targets, AlignTarget):
        return evaluate(samples, extents, pose, targets, weights)
    parts = [evaluate(samples, extents, pose, t, weights) for t in targets]
    if len(parts) == 1:
        return parts[0]
    keys = sorted(set().union(*(p.values for p in parts)))
    return Terms(
        torch.stack([p.total for p in parts]).sum(0),
        torch.stack([p.iou for p in parts]).mean(0),
        {k: torch.stack([p.values[k] for p in parts if k in p.values]).sum(0) for k in keys},
    )
