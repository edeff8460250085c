"""Batched gradient fitting of placements: Adam on SoftPose parameters.

All B hypotheses are optimised together in one soft-render pass per step; each keeps
the best placement it reached (the objective is not monotonic under Adam), and
parameters can be frozen (the C2F step fixes the scale).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from pipeline.align.adam import Adam
from pipeline.align.bounds import bound_log_scale
from pipeline.align.objective import Terms, Weights, evaluate_views
from pipeline.align.target import AlignTarget
from pipeline.render.soft import SoftPose, SurfaceSamples


@dataclass(frozen=True)
class Steps:
    """Adam settings: iterations, learning rates (radians, metres, log scale), and
    whether the scale is fitted and kept within the label's size bounds."""

    iterations: int = 24
    lr_rotation: float = 0.05
    lr_translation: float = 0.02
    lr_scale: float = 0.03
    fit_scale: bool = True
    #: Project the scales into the target's size_bounds after every step (render-compare).
    bound_size: bool = False


def fit(
    samples: SurfaceSamples,
    extents: np.ndarray,
    T0: np.ndarray,
    target: AlignTarget | Sequence[AlignTarget],
    weights: Weights,
    steps: Steps,
    upright: bool = True,
) -> tuple[np.ndarray, Terms]:
    """Optimise B placements from T0 (B, 4, 4); returns the best T (B, 4, 4) each
    reached and its Terms (evaluated at that T), on the samples' device. Several
    targets (one object's views in one world frame) are fitted together
    (`objective.evaluate_views`); the size bounds are the first's."""
    device = samples.points.device
    pose = SoftPose.around(T0, rotation="yaw" if upright else "full", device=device)
    rot = pose.yaw if upright else pose.rotvec
    assert rot is not None  # SoftPose.around sets the one its rotation asks for
    groups: list[tuple[list[torch.Tensor], float]] = [
        ([rot], steps.lr_rotation),
        ([pose.translation], steps.lr_translation),
    ]
    if steps.fit_scale:
        groups.append(([pose.log_scale], steps.lr_scale))
    else:
        pose.log_scale.requires_grad_(False)
    opt = Adam(groups)
    first = target if isinstance(target, AlignTarget) else target[0]
    bounds = first.size_bounds if steps.bound_size else None
    best_T = torch.as_tensor(np.asarray(T0, dtype=np.float32), device=device).clone()
    best: Terms | None = None
    # iterations + 1 evaluations: the last update is scored too, and never stepped from.
    for k in range(steps.iterations + 1):
        terms = evaluate_views(samples, extents, pose, target, weights)
        with torch.no_grad():
            T = pose.matrix()
            if best is None:
                best, best_T = terms.detached(), T.clone()
            else:
                better = terms.total < best.total
                best = best.where(better, terms.detached())
                best_T[better] = T[better]
        if k == steps.iterations:
            break
        opt.zero_grad()
        terms.total.sum().backward()
        # Linear decay to a tenth: large first steps reach the basin, small last ones settle.
        opt.step(1.0 - 0.9 * k / max(steps.iterations - 1, 1))
        if bounds is not None and steps.fit_scale:
            with torch.no_grad():
                pose.log_scale.copy_(bound_log_scale(pose.log_scale, extents, bounds))
    assert best is not None  # the loop evaluates at least once
    return best_T.double().cpu().numpy(), best
