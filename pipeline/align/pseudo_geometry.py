"""Pseudo-geometry optimiser (paper section 3.2.3): the best placement of a generated
asset that its own shape allows.

Given an asset in the local frame and the object's ground truth, fit T = [R | t] diag(S)
(R a yaw about world +Z, or any rotation with upright=False; S anisotropic, on the
asset's own axes) by Adam, from several starting yaws so that a symmetric-looking
shape does not trap the fit in a wrong turn:

- `fit_to_mesh`: to the ground-truth surface (world points or a world mesh),
  minimising the bidirectional squared Chamfer distance (conventions section 8). This
  is the benchmark's `pseudo-geometry` upper-bound row: no aligner that keeps the
  generated shape can do better on CD, and it is the label generator for the learned
  predictor (the bench saves every fitted T).
- `fit_to_depth`: to monocular RGBD evidence instead of a mesh: the single-directional
  Chamfer from the back-projected depth points to the placed surface plus
  lambda_MASK x L_MASK of the soft silhouette in the crop camera, through the
  aligners' batched fitting (`pipeline.align.fit`).

Both start every yaw hypothesis with the scale at which the asset's box spans the
target's extent along that hypothesis' axes, so a turn of 90 deg swaps the scales.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree

from pipeline.align.adam import Adam
from pipeline.align.objective import gather_rows, nearest, place, place_normals, split_distance
from pipeline.errors import Pano3DError
from pipeline.geometry.surface import sample_surface
from pipeline.geometry.transforms import affine_from_rts, yaw_matrix
from pipeline.render.soft import SoftPose

#: Default starting yaws: every 45 deg from the target's principal footprint axis.
STARTS = 8
#: Default weight of L_MASK in `fit_to_depth` (the paper's lambda_MASK).
LAMBDA_MASK = 1.0


@dataclass(frozen=True)
class PseudoFit:
    """T (4, 4) local -> world, the objective at T (m^2 for `fit_to_mesh`), the yaw the
    winning start began from (degrees, world) and the wall seconds of the fit."""

    T: np.ndarray
    loss: float
    start_yaw_deg: float
    seconds: float


@dataclass(frozen=True)
class FitSettings:
    """Adam budget of `fit_to_mesh`: a coarse pass on every start with `coarse_points`
    samples per side (plain Chamfer: a wide basin), then the best start alone on the
    surface form of the Chamfer: each sample's offset to its nearest neighbour in the
    other set's `pool` points, split along that neighbour's normal (weight 1) and
    across it (`tangential`). Point-to-point distances between two finite sample sets
    never reach zero and pull the scale; the split converges to the surface itself.
    Each fine step draws `fine_points` fresh samples."""

    starts: int = STARTS
    coarse_points: int = 256
    coarse_iterations: int = 80
    fine_points: int = 2048
    fine_iterations: int = 80
    pool: int = 10_000
    tangential: float = 0.05
    lr_rotation: float = 0.05
    lr_translation: float = 0.03
    lr_scale: float = 0.03


def principal_yaw(points: np.ndarray) -> float:
    """Yaw (radians) of the main axis of the points' (N, 3) floor footprint (PCA of x-y)."""
    xy = points[:, :2] - points[:, :2].mean(axis=0)
    w, v = np.linalg.eigh(xy.T @ xy)
    major = v[:, int(np.argmax(w))]
    return math.atan2(major[1], major[0])


def start_transforms(local: np.ndarray, world: np.ndarray, yaws: list[float]) -> np.ndarray:
    """(B, 4, 4) starting T for local points (N, 3) and target world points (M, 3): per
    yaw, the scale per local axis that makes the local box span the world points' extent
    along the turned axes, and the translation that puts the box centres together."""
    lo, hi = local.min(axis=0), local.max(axis=0)
    local_extent = np.maximum(hi - lo, 1e-6)
    local_centre = (lo + hi) / 2
    out = []
    for yaw in yaws:
        R = yaw_matrix(yaw)
        in_axes = world @ R  # world points in the turned local axes
        w_lo, w_hi = in_axes.min(axis=0), in_axes.max(axis=0)
        s = np.maximum(w_hi - w_lo, 1e-6) / local_extent
        centre = R @ ((w_lo + w_hi) / 2)
        out.append(affine_from_rts(R, centre - R @ (s * local_centre), s))
    return np.stack(out)


def surface_samples(mesh: trimesh.Trimesh, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) points uniform by area and their (n, 3) unit face normals."""
    points, faces = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(points, dtype=np.float64), np.asarray(mesh.face_normals[faces], dtype=np.float64)


def _chamfer(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(B,) bidirectional squared Chamfer of a (B, N, 3) and b (B, M, 3) (conventions
    section 8); the correspondences are found without gradients, the distances carry them."""
    ab = (a - gather_rows(b, nearest(a, b))).square().sum(-1).mean(1)
    ba = (b - gather_rows(a, nearest(b, a))).square().sum(-1).mean(1)
    return ab + ba


def _adam(pose: SoftPose, settings: FitSettings) -> Adam:
    rot = pose.yaw if pose.yaw is not None else pose.rotvec
    assert rot is not None  # SoftPose.around sets one of the two
    return Adam(
        [
            ([rot], settings.lr_rotation),
            ([pose.translation], settings.lr_translation),
            ([pose.log_scale], settings.lr_scale),
        ]
    )


def _step(opt: Adam, k: int, iterations: int, floor: float, loss: torch.Tensor) -> None:
    """Adam step k of `iterations`, at the rate of a cosine decay to `floor` x the rate:
    long steps find the basin, short ones settle in it."""
    opt.zero_grad()
    loss.sum().backward()
    opt.step(floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * min(k / max(iterations - 1, 1), 1.0))))


def fit_to_mesh(
    asset: trimesh.Trimesh,
    target: trimesh.Trimesh,
    *,
    upright: bool = True,
    settings: FitSettings = FitSettings(),
    yaws: list[float] | None = None,
    seed: int = 0,
    device: torch.device | str = "cpu",
) -> PseudoFit:
    """Fit the local-frame asset to the ground-truth world mesh, from `yaws` (radians,
    world; default: `settings.starts` turns from the target's principal footprint axis)
    with the box-spanning scale of each. Returns the PseudoFit with loss = the
    bidirectional squared Chamfer (m^2) of `fine_points` fresh samples of each at the
    fitted T (never zero: the samples are finite).

    The fit runs on `device`; the fine pass's nearest neighbours come from k-d trees on
    the CPU (exact, as on the CPU path), so each fine step copies its (n, 3) placed
    samples to the host and the neighbour indices back."""
    t0 = time.perf_counter()
    if len(target.faces) == 0 or len(asset.faces) == 0:
        raise Pano3DError("the pseudo-geometry fit needs meshes with faces (the asset and the ground truth)")
    local, local_n = surface_samples(asset, settings.pool, seed)
    world, world_n = surface_samples(target, settings.pool, seed + 1)
    if yaws is None:
        base = principal_yaw(world)
        yaws = [base + 2 * math.pi * k / settings.starts for k in range(settings.starts)]
    rotation = "yaw" if upright else "full"
    rng = np.random.default_rng(seed)
    f32 = torch.float32
    local_t, local_nt = (torch.as_tensor(a, dtype=f32, device=device) for a in (local, local_n))
    world_t, world_nt = (torch.as_tensor(a, dtype=f32, device=device) for a in (world, world_n))

    def draw(n: int) -> torch.Tensor:
        return torch.as_tensor(rng.choice(settings.pool, n, replace=False), device=device)

    # Coarse: every start, plain Chamfer on one fixed subset.
    pose = SoftPose.around(start_transforms(local, world, yaws), rotation=rotation, device=device)
    a, b = local_t[draw(settings.coarse_points)], world_t[draw(settings.coarse_points)]
    b = b.expand(len(yaws), -1, -1)
    opt = _adam(pose, settings)
    for k in range(settings.coarse_iterations):
        _step(opt, k, settings.coarse_iterations, 0.1, _chamfer(place(pose, a), b))
    with torch.no_grad():
        # Judged on a larger fresh draw: a start turned by 90 deg with its scales swapped
        # can come close on the few coarse points.
        judge = 1024
        best = int(
            torch.argmin(_chamfer(place(pose, local_t[draw(judge)]), world_t[draw(judge)].expand(len(yaws), -1, -1)))
        )
        T_best = pose.matrix()[best].double().cpu().numpy()

    # Fine: the best start on the surface form, fresh samples each step.
    pose = SoftPose.around(T_best[None], rotation=rotation, device=device)
    opt = _adam(pose, settings)
    n = settings.fine_points
    world_tree = cKDTree(world)
    for step in range(settings.fine_iterations):
        x = place(pose, local_t[draw(n)])[0]  # (n, 3) asset samples, placed
        j = torch.as_tensor(world_tree.query(x.detach().cpu().numpy())[1], device=device)
        loss = split_distance((x - world_t[j])[None], world_nt[j][None], settings.tangential).mean(1)
        with torch.no_grad():
            placed_pool = place(pose, local_t)[0].cpu().numpy()
        y = world_t[draw(n)]  # (n, 3) ground-truth samples
        near = torch.as_tensor(cKDTree(placed_pool).query(y.cpu().numpy())[1], device=device)
        offset = (y - place(pose, local_t[near])[0])[None]
        loss = loss + split_distance(offset, place_normals(pose, local_nt[near]), settings.tangential).mean(1)
        _step(opt, step, settings.fine_iterations, 0.01, loss)
    with torch.no_grad():
        T = pose.matrix()[0].double().cpu().numpy()
        final = float(_chamfer(place(pose, local_t[draw(n)]), world_t[draw(n)][None])[0])
    return PseudoFit(T, final, math.degrees(yaws[best]), time.perf_counter() - t0)


def fit_to_depth(
    asset: trimesh.Trimesh,
    target,
    *,
    upright: bool = True,
    starts: int = STARTS,
    lambda_mask: float = LAMBDA_MASK,
    iterations: int = 80,
    samples: int = 1024,
    seed: int = 0,
) -> PseudoFit:
    """Fit the local-frame asset to an object's RGBD evidence: `target` is its
    `pipeline.align.target.AlignTarget` (crop camera, mask, back-projected depth
    points). Objective: single-directional Chamfer from the points to the placed
    surface + lambda_mask x L_MASK; loss is that objective at the returned T. Runs on
    the target's device."""
    from pipeline.align.fit import Steps, fit
    from pipeline.align.hypotheses import local_extents
    from pipeline.align.objective import Weights
    from pipeline.align.target import MIN_POINTS
    from pipeline.render.soft import soft_samples

    t0 = time.perf_counter()
    if target.points is None or len(target.points) < MIN_POINTS:
        raise Pano3DError(
            f"the RGBD pseudo-geometry fit needs the object's depth points; this object has fewer than {MIN_POINTS}"
        )
    points = target.points.cpu().numpy().astype(np.float64)
    local = sample_surface(asset, 5000, seed=seed).points
    base = principal_yaw(points)
    yaws = [base + 2 * math.pi * k / starts for k in range(starts)]
    T0 = start_transforms(local, points, yaws)
    weights = Weights(mask=lambda_mask, chamfer=1.0, depth=0.0, bottom=0.0, contact=0.0, shape=0.0, size=0.0, photo=0.0)
    T, terms = fit(
        soft_samples(asset, samples, seed=seed, device=target.device),
        local_extents(asset),
        T0,
        target,
        weights,
        Steps(iterations=iterations),
        upright=upright,
    )
    best = int(torch.argmin(terms.total))
    return PseudoFit(
        np.asarray(T[best], dtype=np.float64),
        float(terms.total[best]),
        math.degrees(yaws[best]),
        time.perf_counter() - t0,
    )
