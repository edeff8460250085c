"""Benchmark metrics, exactly as conventions section 8 defines them.

- Point sets: n = 10,000 points per object, sampled uniformly by area on the surface
  with a fixed seed (`pipeline.geometry.surface.sample_surface`, independent draws); a
  scene's point set concatenates its objects' points.
- CD (squared, m^2): mean_x min_y |x - y|^2 + mean_y min_x |y - x|^2.
- F-Score@tau (tau = 0.1 m): harmonic mean of precision (share of predicted points within
  tau of the ground truth) and recall (share of ground-truth points within tau of the
  prediction).
- IoU-B: volumetric IoU of gravity-aligned oriented boxes (centre, extents, yaw), exact:
  footprint polygon intersection area x vertical overlap, over the union volume
  (`pipeline.geometry.boxes.box_iou`).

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
from scipy.spatial import cKDTree

from pipeline.errors import Pano3DError
from pipeline.geometry.boxes import OrientedBox, as_points, box_iou

N_POINTS = 10_000
TAU = 0.1


@dataclass(frozen=True)
class PointMetrics:
    """Chamfer distance (m^2) and F-Score of one predicted / ground-truth point-set pair."""

    chamfer: float
    f_score: float
    precision: float
    recall: float


def point_metrics(X: np.ndarray, Y: np.ndarray, tau: float = TAU) -> PointMetrics:
    """CD and F-Score@tau of predicted points X (N, 3) against ground truth Y (M, 3), one KD query each way."""
    X, Y = as_points(X, "predicted points"), as_points(Y, "ground-truth points")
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
