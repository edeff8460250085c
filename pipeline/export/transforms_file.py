"""transforms.json: every object's placement in world and export axes, its history and
timing, failed objects included. Schema: docs/transforms.schema.json (draft 2020-12).

    version          integer format version (TRANSFORMS_VERSION)
    axes             {"world": "z-up", "export": <PLY axes>, "world_to_export": C (4x4)}
    camera_height    metres above the floor
    layout           {camera_height, ceiling_height, polygon [[x, y], ...], source} or null
    upright          {roll_deg, pitch_deg, rotation C (3x3, input camera -> world), applied,
                     lines, pole_caps [top, bottom], skipped?} or null (pipeline.geometry.upright)
    objects          per instance: name, label, asset (source or null), status
                     ("placed" | "failed"), error (failed only), T_world and T_export
                     (4x4 row-major; null when failed), stages [{stage, T_world, score}],
                     mask_iou (null when not computed), match {kind, score,
                     stand_in} (what its shape is; null without an asset), support ("floor", "wall",
                     another object's name, or null), warnings [text] (what makes
                     the placement doubtful; pipeline/export/diagnostics.py),
                     seconds {stage: s}, files {glb, ply} (paths relative to the
                     folder, placed objects)
    scene_ply        {count, background, objects {name: [start, stop]}}: which rows of
                     scene.ply hold the background ([0, n], or null without one) and
                     each placed object's Gaussians (pipeline/export/scene_export.py)
    warnings         the scene's warnings: inputs, stage fallbacks, the summary of
                     doubtful objects
    views            only for a scene fused from several panoramas (pipeline/multiview/compose.py):
                     {reference, poses ("poses.json" | "registered"), views [{name, panorama,
                     c2w (4x4, reference frame), camera_height, registration}], objects
                     {name: {views, asset_view}}}

T_export = C T_world C^-1 (see `axes`): the placement for a local-frame mesh expressed
in the export axes. Non-finite numbers become null (JSON has no NaN).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import __version__
from pipeline.export.axes import transform_to_axes, world_to_axes
from pipeline.export.diagnostics import match_of
from pipeline.scene import Layout, ObjectResult, SceneResult

TRANSFORMS_VERSION = 1


def _number(x: float) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _matrix(T: np.ndarray) -> list[list[float | None]]:
    return [[_number(v) for v in row] for row in np.asarray(T, dtype=np.float64)]


def layout_entry(layout: Layout | None) -> dict[str, Any] | None:
    if layout is None:
        return None
    polygon = None if layout.polygon is None else [[_number(x), _number(y)] for x, y in np.asarray(layout.polygon)]
    return {
        "camera_height": _number(layout.camera_height),
        "ceiling_height": None if layout.ceiling_height is None else _number(layout.ceiling_height),
        "polygon": polygon,
        "source": layout.source,
    }


def object_entry(obj: ObjectResult, axes: str, files: dict[str, str] | None = None) -> dict[str, Any]:
    """One object's transforms.json entry. An object that is not placed is written as
    failed; without an error of its own it says that no stage placed it."""
    placed = obj.status == "placed" and obj.T is not None
    entry: dict[str, Any] = {
        "name": obj.name,
        "label": obj.label,
        "asset": obj.asset.source if obj.asset is not None else None,
        "status": "placed" if placed else "failed",
    }
    if not placed:
        entry["error"] = obj.error or f"no stage placed this object (status {obj.status!r})"
    entry["T_world"] = _matrix(obj.world_T()) if placed else None
    entry["T_export"] = _matrix(transform_to_axes(obj.world_T(), axes)) if placed else None
    entry["stages"] = [
        {"stage": s.stage, "T_world": _matrix(s.T), "score": {k: _number(v) for k, v in s.score.items()}}
        for s in obj.history
    ]
    entry["mask_iou"] = None if obj.mask_iou is None else _number(obj.mask_iou)
    entry["support"] = obj.support
    match = match_of(obj)
    entry["match"] = None if match is None else {**match, "score": _number(match["score"])}
    entry["warnings"] = list(obj.warnings)
    entry["seconds"] = {k: _number(v) for k, v in obj.seconds.items()}
    if files:
        entry["files"] = dict(files)
    return entry


def transforms_document(
    result: SceneResult,
    axes: str,
    files: dict[str, dict[str, str]] | None = None,
    scene_ply: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The transforms.json content; files: per instance name, its {glb, ply} paths;
    scene_ply: the rows of scene.ply (`scene_export.scene_ply_rows`), left out when None."""
    files = files or {}
    doc: dict[str, Any] = {
        "version": TRANSFORMS_VERSION,
        "generator": f"Pano3DComposer {__version__}",
        "axes": {"world": "z-up", "export": axes, "world_to_export": _matrix(world_to_axes(axes))},
        "camera_height": _number(result.camera_height),
        "layout": layout_entry(result.background.layout),
        "upright": result.upright,
        "objects": [object_entry(o, axes, files.get(o.name)) for o in result.objects],
        "warnings": list(result.warnings),
    }
    if scene_ply is not None:
        doc["scene_ply"] = scene_ply
    if result.views is not None:
        doc["views"] = result.views
    return doc


def write_transforms(
    result: SceneResult,
    path: str | Path,
    axes: str,
    files: dict[str, dict[str, str]] | None = None,
    scene_ply: dict[str, Any] | None = None,
) -> Path:
    """Write transforms.json (see `transforms_document`). Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = transforms_document(result, axes, files, scene_ply)
    path.write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n")
    return path
