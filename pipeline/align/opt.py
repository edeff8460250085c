"""The `opt` aligner: the paper's OPT baseline (section 5, REPARO-style).

R, t and the anisotropic S are optimised with Adam from a naive start - the centroid
of the object's points, the scale at which the asset's box spans their extent, yaw
0 - on the mask loss (L2 + 1 - IoU of the soft silhouette, L_MASK), the
single-directional Chamfer from the points to the placed surface and a photometric
term, for a fixed number of iterations. No hypotheses, no floor or contact terms:
the baseline's known weaknesses (local minima in yaw, sensitivity to depth errors
and occlusion) are kept on purpose. The points are the measured depth, or the floor
prior's pseudo cloud without depth.
"""

from __future__ import annotations

import numpy as np
import trimesh

from pipeline.align.fit import Steps, fit
from pipeline.align.hypotheses import local_extents
from pipeline.align.objective import Weights
from pipeline.align.target import MIN_POINTS, AlignTarget
from pipeline.errors import Pano3DError
from pipeline.geometry import affine_from_rts
from pipeline.render.soft import soft_samples

OPT_WEIGHTS = Weights(mask=1.0, chamfer=1.0, depth=0.0, bottom=0.0, contact=0.0, shape=0.0, size=0.0, photo=0.5)


def naive_start(points: np.ndarray, extents: np.ndarray) -> np.ndarray:
    """(4, 4) T at the points' (N, 3) centroid, yaw 0, uniform scale = largest extent of
    the points / largest side of the asset."""
    span = points.max(axis=0) - points.min(axis=0)
    return affine_from_rts(np.eye(3), points.mean(axis=0), float(span.max() / extents.max()))


def align_opt(
    mesh: trimesh.Trimesh,
    target: AlignTarget,
    iterations: int = 40,
    upright: bool = True,
    samples: int = 1024,
    seed: int = 0,
) -> tuple[np.ndarray, dict[str, float]]:
    """T (4, 4) local -> world and its scores (objective terms, mask_iou)."""
    if target.points is None or len(target.points) < MIN_POINTS:
        raise Pano3DError(
            "the opt aligner starts from the object's depth points and this object has none "
            "(no depth and no floor prior); use align.backend=render-compare"
        )
    extents = local_extents(mesh)
    surface = soft_samples(mesh, samples, seed=seed, device=target.device)
    T0 = naive_start(target.points.cpu().numpy().astype(np.float64), extents)
    steps = Steps(iterations=iterations, lr_rotation=0.05, lr_translation=0.02, lr_scale=0.03)
    T, terms = fit(surface, extents, T0[None], target, OPT_WEIGHTS, steps, upright=upright)
    return T[0], terms.row(0)
