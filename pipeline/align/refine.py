"""Coarse-to-fine refinement, C2F (paper section 4).

At step k the object is rendered at T^(k) in the compare view and a refiner turns
(current render, target) into a rigid update dT^(k) with the scale fixed; the
candidate T = dT^(k) T^(k) is accepted when the single-directional Chamfer between
the pseudo point cloud and the placed object improves. The loop stops when the
improvement L^(k) - L^(k+1) is below tau (a rejected candidate improves nothing) or
k + 1 = K_max. Every step is returned.

`Refiner` is the interface a learned refiner (a later issue) implements;
`RenderCompareStep` is the CPU one: a few gradient steps of the aligner's objective
from T^(k), scale fixed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch
from scipy.spatial import cKDTree

from pipeline.align.fit import Steps, fit
from pipeline.align.objective import Weights
from pipeline.align.target import AlignTarget
from pipeline.geometry.transforms import transform_points
from pipeline.render.soft import SoftPose, SoftRender, SurfaceSamples, soft_render


class Refiner(Protocol):
    """C2F refiner: the render of the object at T (4, 4) and the target in, a rigid
    world-frame update dT (4, 4) out (T_next = dT @ T; the scale is not changed)."""

    def __call__(self, render: SoftRender, target: AlignTarget, T: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class RenderCompareStep:
    """Refiner `render-compare-step`: `iterations` Adam steps of the objective from T,
    rotation and translation only."""

    samples: SurfaceSamples
    extents: np.ndarray
    weights: Weights
    iterations: int = 4
    upright: bool = True

    def __call__(self, render: SoftRender, target: AlignTarget, T: np.ndarray) -> np.ndarray:
        # The render of T is the interface's input; the gradient steps render their own.
        steps = Steps(iterations=self.iterations, lr_rotation=0.01, lr_translation=0.005, fit_scale=False)
        T_new, _ = fit(self.samples, self.extents, T[None], target, self.weights, steps, upright=self.upright)
        return T_new[0] @ np.linalg.inv(T)


@dataclass(frozen=True)
class C2FStep:
    """One C2F step: k, the candidate T (4, 4), the Chamfer (m^2) before and at the
    candidate, and whether it was accepted."""

    k: int
    T: np.ndarray
    chamfer_before: float
    chamfer: float
    accepted: bool


def one_way_chamfer(points: np.ndarray, surface_local: np.ndarray, T: np.ndarray) -> float:
    """Mean squared distance (m^2) from points (N, 3) to the local surface points (M, 3) placed by T."""
    d, _ = cKDTree(transform_points(T, surface_local)).query(points)
    return float(np.mean(d**2))


def rigid(dT: np.ndarray) -> np.ndarray:
    """The nearest rigid transform to dT (4, 4): a refiner's update may carry round-off."""
    U, _, Vt = np.linalg.svd(dT[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R, dT[:3, 3]
    return out


def coarse_to_fine(
    T0: np.ndarray,
    target: AlignTarget,
    samples: SurfaceSamples,
    surface_local: np.ndarray,
    refiner: Refiner,
    max_steps: int = 5,
    tau: float = 0.001,
) -> tuple[np.ndarray, list[C2FStep]]:
    """Refine T0 (4, 4) against target (module docstring); target.points is the pseudo
    point cloud P_pseudo, surface_local (M, 3) the asset's surface points for the
    Chamfer. Returns the final T and every step."""
    if target.points is None or len(target.points) == 0:
        return T0, []
    points = target.points.cpu().numpy().astype(np.float64)
    T = np.asarray(T0, dtype=np.float64)
    loss = one_way_chamfer(points, surface_local, T)
    steps: list[C2FStep] = []
    for k in range(max_steps):
        with torch.no_grad():
            pose = SoftPose.around(T, requires_grad=False, device=target.device)
            render = soft_render(samples, pose, target.camera, light=None)
        candidate = rigid(refiner(render, target, T)) @ T
        cand_loss = one_way_chamfer(points, surface_local, candidate)
        accepted = cand_loss < loss
        steps.append(C2FStep(k, candidate, loss, cand_loss, bool(accepted)))
        improvement = loss - cand_loss if accepted else 0.0
        if accepted:
            T, loss = candidate, cand_loss
        if improvement < tau:
            break
    return T, steps
