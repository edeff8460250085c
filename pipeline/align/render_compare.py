"""The `render-compare` aligner: multi-hypothesis render-and-compare (issue 7).

1. Hypotheses: the given transforms (a generator's or A-VGGT's, `align.init=a-vggt`),
   and yaws from the hints plus `yaws` uniform ones; for each yaw,
   the box its visible points imply (`hypotheses.box_placement`: translation from the
   depth points or the floor prior's pseudo cloud, scale from their extent), and
   without measured depth also the box at the label's typical height.
   Every hypothesis is brought within the label's size bounds (`bounds`), and the
   Adam run keeps it there.
2. All hypotheses are scored in one batched soft-render pass of the objective
   (silhouette, Chamfer to the points, depth, floor / support contact, priors).
3. The best `keep` are refined together by a short Adam run; the best is kept.

Works with measured depth (uses it) and without (the prior's points, contacts and
bottom height, and the size prior). Deterministic for a given seed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
import trimesh

from pipeline.align.bounds import bound_transform
from pipeline.align.fit import Steps, fit
from pipeline.align.hypotheses import box_placement, local_extents, uniform_yaws, visible_scale
from pipeline.align.objective import Weights, evaluate
from pipeline.align.target import AlignTarget, angular_size
from pipeline.errors import Pano3DError
from pipeline.geometry import affine_from_rts, yaw_matrix
from pipeline.render.soft import SoftPose, soft_samples

#: Objective weights with measured depth, and with the depth prior only.
MEASURED = Weights(mask=1.0, chamfer=1.0, depth=1.0, bottom=1.0, contact=0.0, shape=0.3, size=0.005)
PRIOR_ONLY = Weights(mask=1.0, chamfer=0.2, depth=0.0, bottom=1.0, contact=1.0, shape=0.05, size=0.05)


@dataclass(frozen=True)
class RenderCompareSettings:
    """samples: surface samples of the asset; yaws: uniform yaw hypotheses; keep:
    hypotheses refined by Adam; steps: the Adam run."""

    samples: int = 1024
    yaws: int = 8
    keep: int = 2
    steps: Steps = field(default_factory=lambda: Steps(iterations=24, bound_size=True))


def weights_for(target: AlignTarget) -> Weights:
    return MEASURED if target.measured else PRIOR_ONLY


def initial_placements(
    target: AlignTarget, extents: np.ndarray, hint_yaws: Sequence[float], hint_Ts: Sequence[np.ndarray], yaws: int
) -> np.ndarray:
    """(B, 4, 4) upright hypotheses (module docstring, step 1)."""
    all_yaws = list(hint_yaws) + list(uniform_yaws(yaws))
    out = [np.asarray(T, dtype=np.float64) for T in hint_Ts]
    points = None if target.points is None else target.points.cpu().numpy().astype(np.float64)
    prior_scale = None
    if target.size_prior is not None and extents[2] > 1e-3:
        prior_scale = float(target.size_prior[2]) / float(extents[2])
    if points is None:
        return np.stack(out + [_prior_placement(target, extents, y, prior_scale) for y in all_yaws])
    for yaw in all_yaws:
        scales = [visible_scale(points, yaw, extents)]
        if not target.measured and prior_scale is not None:
            scales.append(prior_scale)
        out += [box_placement(points, yaw, extents, s, target.bottom_z) for s in scales]
    return np.stack(out)


def _prior_placement(target: AlignTarget, extents: np.ndarray, yaw: float, scale: float | None) -> np.ndarray:
    """Without any points: the asset at its typical size (or 1 m), at the distance where
    that size spans the mask's angle, along the view's axis."""
    s = scale if scale is not None else 1.0
    angle = max(angular_size(target), 1e-3)
    distance = s * float(np.max(extents)) / (2.0 * math.tan(angle / 2.0))
    centre = target.camera.c2w[:3, 2] * distance
    return affine_from_rts(yaw_matrix(yaw), centre, s)


def align_render_compare(
    mesh: trimesh.Trimesh,
    target: AlignTarget,
    hint_yaws: Sequence[float] = (),
    hint_Ts: Sequence[np.ndarray] = (),
    upright: bool = True,
    settings: RenderCompareSettings = RenderCompareSettings(),
    seed: int = 0,
) -> tuple[np.ndarray, dict[str, float]]:
    """T (4, 4) local -> world of the local-frame `mesh` that best explains `target`,
    and its scores (objective terms, mask_iou, hypotheses)."""
    if target.mask.sum() < 1.0:
        raise Pano3DError(
            "the mask covers less than one pixel of the compare view; the object is too small "
            "to align (drop it or give a larger mask)"
        )
    extents = local_extents(mesh)
    samples = soft_samples(mesh, settings.samples, seed=seed, device=target.device)
    weights = weights_for(target)
    T0 = initial_placements(target, extents, hint_yaws, hint_Ts, settings.yaws)
    T0 = np.stack([bound_transform(T, extents, target.size_bounds) for T in T0])
    with torch.no_grad():
        terms = evaluate(
            samples, extents, SoftPose.around(T0, requires_grad=False, device=target.device), target, weights
        )
    order = torch.argsort(terms.total)[: settings.keep].tolist()
    T_fit, fitted = fit(samples, extents, T0[order], target, weights, settings.steps, upright=upright)
    b = int(torch.argmin(fitted.total))
    return T_fit[b], fitted.row(b) | {"hypotheses": float(len(T0))}
