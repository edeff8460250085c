"""The views of a multi-panorama scene folder (conventions section 7), with their poses.

    panoramas/<view>.png|.jpg   masks/<view>/<instance>.png   depth/<view>.npy|.png
    poses.json {view: 4x4 camera-to-world}   gt.json (synthetic: per-view camera heights)

Views are in sorted order; the first is the reference (the world origin unless
poses.json says otherwise). Poses come from poses.json when it gives every view, else
each further view is registered to the first from the images
(`pipeline.multiview.register.register_pair`). Camera heights per view, as the
single-view depth stage finds them: the config's `camera_height`, else gt.json's
(`views.<view>.camera_height`, or `camera_height` for the first view), else measured on
the view's depth (the floor around the nadir, off its masks). Registration assumes
`default_camera_height` for a reference view without one, and derives a further view's
from its pose (`register_pair`: both cameras level). Nothing is decoded until `load_poses`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.config import PipelineConfig
from pipeline.errors import Pano3DError
from pipeline.io.scene_folder import DEPTH_SUFFIXES, PANORAMA_SUFFIXES


@dataclass
class ViewFiles:
    """One view's files (None when absent) and its camera height when the folder gives one."""

    name: str
    panorama: Path
    masks: Path | None
    depth: Path | None
    camera_height: float | None


@dataclass
class MultiViewFolder:
    """Every view of a scene folder; `poses` holds poses.json's (4, 4) c2w per view when given."""

    root: Path
    views: list[ViewFiles]
    poses: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def names(self) -> list[str]:
        return [v.name for v in self.views]


def _height(gt: dict | None, view: str, first: bool) -> float | None:
    if not isinstance(gt, dict):
        return None
    entry = (gt.get("views") or {}).get(view, {})
    h = entry.get("camera_height") if isinstance(entry, dict) else None
    if h is None and first:
        h = gt.get("camera_height")
    return float(h) if isinstance(h, (int, float)) else None


def _read_poses(path: Path, names: list[str]) -> dict[str, np.ndarray]:
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise Pano3DError(f"poses {path} is not valid JSON ({exc}); fix or remove it") from None
    if not isinstance(data, dict):
        raise Pano3DError(f'poses {path} must map view names to 4x4 matrices, e.g. {{"{names[0]}": [[1,0,0,0], ...]}}')
    out = {}
    for view, value in data.items():
        try:
            pose = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            pose = np.zeros(0)
        if pose.shape != (4, 4) or not np.allclose(pose[3], [0, 0, 0, 1]):
            raise Pano3DError(f"poses {path}: the pose of '{view}' must be a 4x4 camera-to-world matrix")
        out[str(view)] = pose
    return out


def is_multi_view(path: str | Path) -> bool:
    """Whether `path` is a scene folder with several panoramas (composed fused, `compose_views`)."""
    pano_dir = Path(path) / "panoramas"
    if not pano_dir.is_dir():
        return False
    return sum(p.is_file() and p.suffix.lower() in PANORAMA_SUFFIXES for p in pano_dir.iterdir()) > 1


def scan_views(path: str | Path) -> MultiViewFolder:
    """Every view's files, poses.json's poses and the camera heights gt.json gives."""
    root = Path(path)
    pano_dir = root / "panoramas"
    if not pano_dir.is_dir():
        raise Pano3DError(f"{root} is not a scene folder: it has no panoramas/ folder (docs/conventions.md section 7)")
    panoramas = sorted(p for p in pano_dir.iterdir() if p.is_file() and p.suffix.lower() in PANORAMA_SUFFIXES)
    if not panoramas:
        raise Pano3DError(f"{pano_dir} holds no panorama; put the equirectangular images there as <view>.png or .jpg")
    gt = None
    if (root / "gt.json").is_file():
        try:
            gt = json.loads((root / "gt.json").read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise Pano3DError(f"ground truth {root / 'gt.json'} is not valid JSON ({exc}); fix or remove it") from None
    views = []
    for k, p in enumerate(panoramas):
        masks = root / "masks" / p.stem
        depth = next(
            (root / "depth" / f"{p.stem}{s}" for s in DEPTH_SUFFIXES if (root / "depth" / f"{p.stem}{s}").is_file()),
            None,
        )
        views.append(ViewFiles(p.stem, p, masks if masks.is_dir() else None, depth, _height(gt, p.stem, k == 0)))
    folder = MultiViewFolder(root, views)
    if (root / "poses.json").is_file():
        folder.poses = _read_poses(root / "poses.json", folder.names)
    return folder


def view_height(view: ViewFiles, rgb_shape: tuple[int, int], config: PipelineConfig) -> float | None:
    """The camera height of one view (metres; see the module's docstring for the order),
    None where nothing tells it."""
    known = config.camera_height or view.camera_height
    if known:
        return float(known)
    if view.depth is not None:
        from pipeline.background.layout import camera_height_from_depth, mask_union
        from pipeline.io.depth import load_depth
        from pipeline.io.masks import read_mask_folder
        from pipeline.stages.depth import NADIR_LAT_DEG

        depth, _ = load_depth(view.depth, rgb_shape, aspect_tolerance=config.inputs.aspect_tolerance)
        found = read_mask_folder(view.masks)[0] if view.masks is not None else []
        masks = [i.mask for i in found if i.mask is not None]
        occupied = mask_union([m for m in masks if m.shape == rgb_shape], rgb_shape)
        h = camera_height_from_depth(depth, np.full(1, np.radians(NADIR_LAT_DEG)), occupied)
        if h is not None and 0.3 < h < 5.0:
            return float(h)
    return None


def load_poses(
    folder: MultiViewFolder, config: PipelineConfig | None = None
) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
    """(c2w (4, 4) per view in the first view's frame, registration report per
    registered view). poses.json is used when it gives every view (re-expressed
    relative to the first); otherwise every further view is registered to the first."""
    from pipeline.io.panorama import read_panorama
    from pipeline.multiview.register import register_pair

    config = config or PipelineConfig()
    names = folder.names
    if all(n in folder.poses for n in names):
        ref = np.linalg.inv(folder.poses[names[0]])
        return {n: ref @ folder.poses[n] for n in names}, {}
    rgb0 = read_panorama(folder.views[0].panorama, aspect_tolerance=config.inputs.aspect_tolerance)[0].rgb
    h0 = view_height(folder.views[0], rgb0.shape[:2], config) or config.default_camera_height
    poses, reports = {names[0]: np.eye(4)}, {}
    for v in folder.views[1:]:
        rgb = read_panorama(v.panorama, aspect_tolerance=config.inputs.aspect_tolerance)[0].rgb
        h = view_height(v, rgb.shape[:2], config)
        reg = register_pair(rgb0, rgb, h0, h, config.registration, (names[0], v.name), config.seed)
        poses[v.name] = reg.c2w
        reports[v.name] = reg.to_dict()
    return poses, reports
