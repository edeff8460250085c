"""Finding the parts of a scene folder (conventions section 7):

    panoramas/<view>.png|.jpg    masks/<view>/<instance>.png    depth/<view>.npy|.png
    poses.json (optional)        boxes.json (optional)          gt.json (synthetic scenes)

boxes.json holds box prompts keyed by view (`pipeline.io.boxes.load_view_boxes`); a
view without masks/<view>/ takes its instances from its entry there.

`load_inputs` builds on one view: the first panorama in sorted order (a warning names it
and the views left out when there are several; `pipeline.multiview.compose` fuses them all).
Depth prefers .npy (exact float metres) over .png when both exist. poses.json is
checked but not used: a single view is the world origin, so a non-identity pose gets
a warning that it is ignored.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.errors import Pano3DError
from pipeline.io.boxes import load_view_boxes

PANORAMA_SUFFIXES = (".png", ".jpg", ".jpeg", ".webp", ".exr")
DEPTH_SUFFIXES = (".npy", ".exr", ".png")  # in order of preference


@dataclass
class SceneFolder:
    """What a scene folder holds for its first view: file paths (None when absent), its
    boxes.json entry, the parsed gt.json, and warnings about what is not used."""

    root: Path
    view: str
    panorama: Path
    masks: Path | None = None
    boxes: dict | None = None
    depth: Path | None = None
    gt: dict | None = None
    warnings: list[str] = field(default_factory=list)


def _read_json(path: Path, what: str):
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise Pano3DError(f"{what} {path} is not valid JSON ({exc}); fix or remove it") from None


def _check_poses(path: Path, view: str) -> list[str]:
    poses = _read_json(path, "poses")
    if not isinstance(poses, dict):
        raise Pano3DError(f'poses {path} must map view names to 4x4 matrices, e.g. {{"{view}": [[1,0,0,0], ...]}}')
    if view not in poses:
        return [f"{path} has no pose for view '{view}'; the view is taken as the world origin"]
    try:
        pose = np.asarray(poses[view], dtype=np.float64)
    except (TypeError, ValueError):
        pose = np.zeros(0)
    if pose.shape != (4, 4):
        raise Pano3DError(
            f"poses {path}: the pose of '{view}' must be a 4x4 panorama-to-world matrix, got shape {pose.shape}"
        )
    if not np.allclose(pose, np.eye(4), atol=1e-6):
        return [
            f"{path}: the pose of '{view}' is not the identity; poses are ignored for a single view "
            "(the panorama centre is the world origin)"
        ]
    return []


def scan_scene_folder(path: str | Path, mask_sources: str) -> SceneFolder:
    """Locate the first view's panorama, masks, depth, poses and gt.json; nothing is decoded.
    mask_sources: how the caller names the other ways to give instances (for messages)."""
    root = Path(path)
    pano_dir = root / "panoramas"
    if not pano_dir.is_dir():
        raise Pano3DError(
            f"{root} is not a scene folder: it has no panoramas/ folder; expected "
            "panoramas/<view>.png, masks/<view>/<instance>.png (see docs/conventions.md section 7), "
            f"or give a panorama file with {mask_sources}"
        )
    panoramas = sorted(p for p in pano_dir.iterdir() if p.is_file() and p.suffix.lower() in PANORAMA_SUFFIXES)
    if not panoramas:
        raise Pano3DError(f"{pano_dir} holds no panorama; put the equirectangular image there as <view>.png or .jpg")
    first = panoramas[0]
    folder = SceneFolder(root=root, view=first.stem, panorama=first)
    if len(panoramas) > 1:
        others = ", ".join(p.name for p in panoramas[1:])
        folder.warnings.append(
            f"{root} has {len(panoramas)} panoramas: this run builds the scene from the first, {first.name}, "
            f"alone ({others} not used here; pano3d compose and the service fuse every view: "
            "pipeline.multiview.compose)"
        )
    masks = root / "masks" / first.stem
    folder.masks = masks if masks.is_dir() else None
    if (root / "boxes.json").is_file():
        folder.boxes = load_view_boxes(root / "boxes.json", [p.stem for p in panoramas]).get(first.stem)
    folder.depth = next(
        (
            root / "depth" / f"{first.stem}{s}"
            for s in DEPTH_SUFFIXES
            if (root / "depth" / f"{first.stem}{s}").is_file()
        ),
        None,
    )
    if (root / "poses.json").is_file():
        folder.warnings += _check_poses(root / "poses.json", first.stem)
    if (root / "gt.json").is_file():
        gt = _read_json(root / "gt.json", "ground truth")
        if not isinstance(gt, dict):
            raise Pano3DError(f"ground truth {root / 'gt.json'} must be a JSON object; fix or remove it")
        folder.gt = gt
    return folder
