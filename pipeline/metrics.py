"""Benchmark metrics, exactly as conventions section 8 defines them.

- Point sets: n = 10,000 points per object, sampled uniformly by area on the surface
  with a fixed seed; a scene's point set concatenates its objects' points.
- CD (squared, m^2): mean_x min_y |x - y|^2 + mean_y min_x |y - x|^2.
- F-Score@tau (tau = 0.1 m): harmonic mean of precision (share of predicted points within
  tau of the ground truth) and recall (share of ground-truth points within tau of the
  prediction).
- IoU-B: volumetric IoU of gravity-aligned oriented boxes (centre, extents, yaw), exact:
  footprint polygon intersection area x vertical overlap, over the union volume.

Object level: one value per object; an object the method failed to place (None) counts
IoU 0 and F 0 and has no CD (NaN, left out of CD means). Scene level: the object
means (-O) plus CD / F on the concatenated scene point sets (-S). All points are world
metres, shape (N, 3).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.spatial import cKDTree
from shapely.geometry import Polygon

from pipeline.errors import Pano3DError

N_POINTS = 10_000
TAU = 0.1


def sample_surface(mesh: trimesh.Trimesh, n: int = N_POINTS, seed: int = 0) -> np.ndarray:
    """(n, 3) points uniform by area on the mesh surface; the same seed gives the same points."""
    triangles = np.asarray(mesh.vertices, dtype=np.float64)[np.asarray(mesh.faces)]
    if len(triangles) == 0:
        raise Pano3DError("cannot sample a mesh without faces")
    edges_1, edges_2 = triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]
    areas = 0.5 * np.linalg.norm(np.cross(edges_1, edges_2), axis=1)
    total = areas.sum()
    if not np.isfinite(total) or total <= 0.0:
        raise Pano3DError("cannot sample a mesh whose surface area is zero or not finite")
    rng = np.random.default_rng(seed)
    cumulative = np.cumsum(areas) / total
    face = np.minimum(np.searchsorted(cumulative, rng.random(n), side="right"), len(areas) - 1)
    # Folding (u, v) back into the triangle keeps the density uniform.
    u, v = rng.random(n), rng.random(n)
    outside = u + v > 1.0
    u[outside], v[outside] = 1.0 - u[outside], 1.0 - v[outside]
    a, b, c = triangles[face, 0], triangles[face, 1], triangles[face, 2]
    return a + u[:, None] * (b - a) + v[:, None] * (c - a)


@dataclass(frozen=True)
class PointMetrics:
    """Chamfer distance (m^2) and F-Score of one predicted / ground-truth point-set pair."""

    chamfer: float
    f_score: float
    precision: float
    recall: float


def _points(X: np.ndarray, name: str) -> np.ndarray:
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 3 or len(X) == 0:
        raise Pano3DError(f"{name} must be a non-empty (N, 3) point array, got shape {X.shape}")
    return X


def point_metrics(X: np.ndarray, Y: np.ndarray, tau: float = TAU) -> PointMetrics:
    """CD and F-Score@tau of predicted points X (N, 3) against ground truth Y (M, 3), one KD query each way."""
    X, Y = _points(X, "predicted points"), _points(Y, "ground-truth points")
    d_xy, _ = cKDTree(Y).query(X)
    d_yx, _ = cKDTree(X).query(Y)
    precision = float(np.mean(d_xy < tau))
    recall = float(np.mean(d_yx < tau))
    f = 2.0 * precision * recall / (precision + recall) if precision + recall > 0.0 else 0.0
    return PointMetrics(float(np.mean(d_xy**2) + np.mean(d_yx**2)), f, precision, recall)


def chamfer_distance(X: np.ndarray, Y: np.ndarray) -> float:
    """Squared bidirectional Chamfer distance (m^2) between point sets (N, 3) and (M, 3)."""
    return point_metrics(X, Y).chamfer


def f_score(X: np.ndarray, Y: np.ndarray, tau: float = TAU) -> tuple[float, float, float]:
    """(F-Score, precision, recall) at threshold tau metres; X predicted, Y ground truth."""
    m = point_metrics(X, Y, tau)
    return m.f_score, m.precision, m.recall


@dataclass(frozen=True)
class OrientedBox:
    """A gravity-aligned box: centre (3,) world metres, extents (3,) full side lengths along
    the box's own x, y, z axes, yaw (radians) the counter-clockwise turn about world +Z
    taking world x to the box's x axis (the box's z axis is world z)."""

    centre: tuple[float, float, float]
    extents: tuple[float, float, float]
    yaw: float

    def footprint(self) -> Polygon:
        """The box's floor rectangle in world x-y."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        hx, hy = self.extents[0] / 2.0, self.extents[1] / 2.0
        corners = [(-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy)]
        return Polygon([(self.centre[0] + c * x - s * y, self.centre[1] + s * x + c * y) for x, y in corners])

    @property
    def volume(self) -> float:
        return float(np.prod(self.extents))


def box_iou(box_a: OrientedBox, box_b: OrientedBox) -> float:
    """Exact volumetric IoU of two gravity-aligned boxes (0 when the union is empty)."""
    z_overlap = min(box_a.centre[2] + box_a.extents[2] / 2, box_b.centre[2] + box_b.extents[2] / 2) - max(
        box_a.centre[2] - box_a.extents[2] / 2, box_b.centre[2] - box_b.extents[2] / 2
    )
    intersection = box_a.footprint().intersection(box_b.footprint()).area * max(z_overlap, 0.0)
    union = box_a.volume + box_b.volume - intersection
    return float(intersection / union) if union > 0.0 else 0.0


def oriented_box_from_points(points: np.ndarray, yaw: float) -> OrientedBox:
    """The tightest gravity-aligned box with the given yaw around points (N, 3)."""
    P = _points(points, "points")
    c, s = math.cos(yaw), math.sin(yaw)
    to_box = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # world -> box axes
    local = P @ to_box.T
    lo, hi = local.min(axis=0), local.max(axis=0)
    centre = to_box.T @ ((lo + hi) / 2.0)
    return OrientedBox(tuple(centre.tolist()), tuple((hi - lo).tolist()), float(yaw))


def yaw_of_transform(T: np.ndarray) -> float:
    """Yaw (radians) of an object transform T (4, 4): the heading of its local x axis on
    the floor, or of its local y axis (minus 90 deg) when x points straight up or down."""
    A = np.asarray(T, dtype=np.float64)[:3, :3]
    x, y = A[:2, 0], A[:2, 1]
    if np.hypot(x[0], x[1]) > 1e-6 * np.linalg.norm(A[:, 0]):
        return math.atan2(x[1], x[0])
    return math.atan2(y[1], y[0]) - math.pi / 2.0


def oriented_box_of_mesh(mesh: trimesh.Trimesh, T: np.ndarray) -> OrientedBox:
    """World box of a local-frame mesh placed by T (4, 4): yaw from T, extents of the
    transformed vertices in that yaw's frame (exact for an upright T)."""
    T = np.asarray(T, dtype=np.float64)
    world = np.asarray(mesh.vertices, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]
    return oriented_box_from_points(world, yaw_of_transform(T))


@dataclass(frozen=True)
class ObjectMetrics:
    """Per-object metrics; chamfer is NaN for an object the method failed to place."""

    chamfer: float
    f_score: float
    precision: float
    recall: float
    iou: float
    placed: bool


def _check_lengths(pred_points, gt_points, pred_boxes, gt_boxes) -> None:
    n = len(gt_points)
    if not (len(pred_points) == len(pred_boxes) == len(gt_boxes) == n) or n == 0:
        raise Pano3DError(
            "need one prediction (or None) per ground-truth object and at least one object; got "
            f"{len(pred_points)} predicted point sets and {len(pred_boxes)} boxes for "
            f"{n} ground-truth point sets and {len(gt_boxes)} boxes"
        )


def object_metrics(
    pred_points: Sequence[np.ndarray | None],
    gt_points: Sequence[np.ndarray],
    pred_boxes: Sequence[OrientedBox | None],
    gt_boxes: Sequence[OrientedBox],
    tau: float = TAU,
) -> list[ObjectMetrics]:
    """Metrics per object; the i-th prediction belongs to the i-th ground-truth object,
    None (points or box) where the method failed on it."""
    _check_lengths(pred_points, gt_points, pred_boxes, gt_boxes)
    out = []
    for p, g, pb, gb in zip(pred_points, gt_points, pred_boxes, gt_boxes):
        if p is None or pb is None:
            out.append(ObjectMetrics(math.nan, 0.0, 0.0, 0.0, 0.0, placed=False))
            continue
        m = point_metrics(p, g, tau)
        out.append(ObjectMetrics(m.chamfer, m.f_score, m.precision, m.recall, box_iou(pb, gb), placed=True))
    return out


@dataclass(frozen=True)
class SceneMetrics:
    """CD-O / F-Score-O / IoU-B (means over objects), CD-S / F-Score-S (scene point sets)
    and the per-object metrics they come from."""

    cd_o: float
    f_score_o: float
    iou_b: float
    cd_s: float
    f_score_s: float
    n_objects: int
    n_failed: int
    objects: tuple[ObjectMetrics, ...]


def scene_metrics(
    pred_points: Sequence[np.ndarray | None],
    gt_points: Sequence[np.ndarray],
    pred_boxes: Sequence[OrientedBox | None],
    gt_boxes: Sequence[OrientedBox],
    tau: float = TAU,
) -> SceneMetrics:
    """Scene metrics (arguments as object_metrics). CD-O averages the placed objects only
    (NaN if none); CD-S / F-Score-S compare the placed objects' points with all
    ground-truth points (NaN / 0 when nothing was placed)."""
    objects = object_metrics(pred_points, gt_points, pred_boxes, gt_boxes, tau)
    placed = [p for p, o in zip(pred_points, objects) if o.placed and p is not None]  # placed ones have points
    if placed:
        scene = point_metrics(np.concatenate(placed), np.concatenate([np.asarray(g) for g in gt_points]), tau)
        cd_s, f_s = scene.chamfer, scene.f_score
    else:
        cd_s, f_s = math.nan, 0.0
    chamfers = [o.chamfer for o in objects if o.placed]
    return SceneMetrics(
        cd_o=float(np.mean(chamfers)) if chamfers else math.nan,
        f_score_o=float(np.mean([o.f_score for o in objects])),
        iou_b=float(np.mean([o.iou for o in objects])),
        cd_s=cd_s,
        f_score_s=f_s,
        n_objects=len(objects),
        n_failed=len(objects) - len(placed),
        objects=tuple(objects),
    )


def mean_over_scenes(scenes: Sequence[SceneMetrics]) -> dict[str, float]:
    """Each scene metric averaged over scenes (NaN values left out), plus the object counts."""
    if not scenes:
        raise Pano3DError("no scenes to average")
    out: dict[str, float] = {}
    for name in ("cd_o", "f_score_o", "iou_b", "cd_s", "f_score_s"):
        values = [getattr(s, name) for s in scenes if not math.isnan(getattr(s, name))]
        out[name] = float(np.mean(values)) if values else math.nan
    out["n_objects"] = float(sum(s.n_objects for s in scenes))
    out["n_failed"] = float(sum(s.n_failed for s in scenes))
    return out
