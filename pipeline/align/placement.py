"""Trying the top k generator candidates in the alignment stage and keeping the best.

Aligners score their fits in their own terms (ICP error, reprojection loss, ...), so
candidates are compared on one aligner-independent measure: the IoU of the placed
asset's silhouette, ray-cast into the crop camera, with the instance mask. k = 1
(the default, `generate.top_k`) aligns the generator's first candidate only.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import cv2
import numpy as np
import trimesh

from pipeline.errors import Pano3DError
from pipeline.render.raycast import RayCaster
from pipeline.scene import Asset, CropView, ObjectResult

#: Side of the silhouette comparison, pixels (the crop camera scaled down).
IOU_RESOLUTION = 128


def placement_iou(mesh: trimesh.Trimesh, T: np.ndarray, view: CropView, resolution: int = IOU_RESOLUTION) -> float:
    """IoU of the mesh placed by T (local -> world) seen by the crop camera with the crop mask."""
    camera = view.camera.scaled(resolution, round(view.camera.height * resolution / view.camera.width))
    rendered = RayCaster([(mesh, np.asarray(T, dtype=np.float64), 0)]).render(camera).mask
    mask = cv2.resize(view.mask.astype(np.uint8), (camera.width, camera.height), interpolation=cv2.INTER_NEAREST) > 0
    union = int((rendered | mask).sum())
    return float((rendered & mask).sum()) / union if union else 0.0


def align_top_k(
    obj: ObjectResult, candidates: Sequence[Asset], k: int, view: CropView, align: Callable[[ObjectResult], None]
) -> None:
    """Align each of the first k candidates with `align` (which places obj using
    obj.asset) and keep the placement whose silhouette matches the mask best; obj ends
    as that trial left it. Raises the first candidate's error when none can be placed."""
    trials = [c for c in candidates[:k] if c.mesh is not None] or ([obj.asset] if obj.asset is not None else [])
    if len(trials) <= 1:
        align(obj)
        return
    best, best_iou, first_error = None, -1.0, None
    for asset in trials:
        trial = dataclasses.replace(obj, asset=asset, history=list(obj.history), seconds=dict(obj.seconds))
        try:
            align(trial)
        except Pano3DError as exc:
            first_error = first_error or exc
            continue
        if trial.T is None:
            continue
        iou = placement_iou(trial.asset_mesh(), trial.T, view)
        if iou > best_iou:
            best, best_iou = trial, iou
    if best is None:
        raise first_error or Pano3DError("no candidate could be placed")
    for f in dataclasses.fields(obj):
        setattr(obj, f.name, getattr(best, f.name))
    if obj.history:
        obj.history[-1].score["candidate_iou"] = best_iou


def per_object_top_k(state, ctx, align: Callable[[ObjectResult], None]) -> Callable[[ObjectResult], None]:
    """Wrap an aligner's per-object function so it tries `generate.top_k` candidates:
    `run_per_object(ctx, state, per_object_top_k(state, ctx, one))`."""
    k = ctx.config.generate.top_k

    def one(obj: ObjectResult) -> None:
        view = state.crops.get(obj.name)
        if k <= 1 or view is None:
            align(obj)
            return
        align_top_k(obj, state.candidates.get(obj.name, []), k, view, align)

    return one
