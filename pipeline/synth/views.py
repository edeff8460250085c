"""Several panoramas of one synthetic room: the ground truth of multi-view registration
and fusion (`pano3d synth --views N`).

View 0 is the room's own camera (`generate_scene`): the world origin, with the scene's
camera height, and it sees every object. Views 1 .. N-1 are level cameras placed inside
the room from their own random stream (`SeedSequence([seed, VIEWS_STREAM])`), so the
room, its objects and view 0 are exactly the single-view scene of the same seed:

- at least `WALL_CLEARANCE` from every wall and `OBJECT_CLEARANCE` from every object's
  footprint (no camera inside or against furniture);
- 1.4-1.7 m above the floor (the synth's camera heights), a random yaw;
- each at a distance from the views before it drawn in [`MIN_BASELINE`, `MAX_BASELINE`]
  (the nearest candidate to that distance), so views spread over the room the way a
  capture from two or three spots does.

Poses are camera-to-world (conventions section 7): a yaw about world Z and the camera
centre (x, y, h_k - h_0), h the camera heights above the floor z = -h_0.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image
from shapely import affinity
from shapely.geometry import Point

from pipeline.assets import AssetLibrary
from pipeline.errors import Pano3DError
from pipeline.geometry.camera import EquirectCamera
from pipeline.geometry.transforms import yaw_matrix
from pipeline.render.raycast import RayCaster
from pipeline.synth.layout import Placed
from pipeline.synth.room import random_camera_xy
from pipeline.synth.scene import (
    _ROOM_ID0,
    MIN_VISIBLE_PX_512,
    ROOM_LIGHT,
    SynthScene,
    _amodal_mask,
    _object_instances,
    _r,
    write_scene,
)

#: Second element of the views' SeedSequence (the issue's number): a stream of its own.
VIEWS_STREAM = 24
MAX_VIEWS = 8
WALL_CLEARANCE = 0.8
OBJECT_CLEARANCE = 0.6
MIN_BASELINE, MAX_BASELINE = 1.0, 3.0
#: Candidate positions drawn per extra view (the one nearest the drawn baseline wins).
CANDIDATES = 200


def view_name(k: int, n_views: int) -> str:
    """File stem of view k: `pano` for a single view (as ever), `view_<k>` for several."""
    return "pano" if n_views == 1 else f"view_{k}"


@dataclass
class SynthView:
    """One rendered view. Arrays are H x 2H panoramas of this view's camera."""

    name: str
    c2w: np.ndarray  # (4, 4) panorama-to-world: a yaw about +Z and the camera centre
    camera_height: float  # metres above the floor
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 ray length from this camera, metres
    instance: np.ndarray  # (H, W) int32 index into the scene's objects, -1 for the room
    amodal: list[np.ndarray]  # per object (H, W) bool


def view_poses(scene: SynthScene, n_views: int) -> list[tuple[np.ndarray, float]]:
    """(c2w (4, 4), camera height) of views 0 .. n_views-1; view 0 is the identity."""
    if not 1 <= n_views <= MAX_VIEWS:
        raise Pano3DError(f"--views must be 1 to {MAX_VIEWS}, got {n_views}")
    rng = np.random.default_rng(np.random.SeedSequence([scene.seed, VIEWS_STREAM]))
    h0 = scene.room.camera_height
    poses = [(np.eye(4), h0)]
    centres = [np.zeros(2)]
    footprints = [p.footprint for p in scene.objects]
    for _ in range(1, n_views):
        target = rng.uniform(MIN_BASELINE, MAX_BASELINE)
        best, best_gap = None, math.inf
        for _ in range(CANDIDATES):
            try:
                xy = random_camera_xy(rng, scene.room.polygon, WALL_CLEARANCE)
            except ValueError:
                break
            pt = Point(xy)
            if any(fp.distance(pt) < OBJECT_CLEARANCE for fp in footprints):
                continue
            gap = abs(min(float(np.linalg.norm(xy - c)) for c in centres) - target)
            if gap < best_gap:
                best, best_gap = xy, gap
        if best is None:
            raise Pano3DError(
                f"room of seed {scene.seed} has no free spot for view {len(poses)} "
                f"({WALL_CLEARANCE} m from walls, {OBJECT_CLEARANCE} m from furniture); try another seed or fewer views"
            )
        height = float(rng.uniform(1.4, 1.7))
        c2w = np.eye(4)
        c2w[:3, :3] = yaw_matrix(float(rng.uniform(-math.pi, math.pi)))
        c2w[:3, 3] = [best[0], best[1], height - h0]
        poses.append((c2w, height))
        centres.append(best)
    return poses


def _in_view(p: Placed, c2w: np.ndarray) -> Placed:
    """The placed object in a level camera's own frame (camera at the origin)."""
    w2c = np.linalg.inv(c2w)
    yaw_v = math.atan2(c2w[1, 0], c2w[0, 0])
    fp = affinity.translate(p.footprint, -c2w[0, 3], -c2w[1, 3])
    return dataclasses.replace(
        p,
        T=w2c @ p.T,
        centre=w2c[:3, :3] @ p.centre + w2c[:3, 3],
        yaw=p.yaw - yaw_v,
        footprint=affinity.rotate(fp, -yaw_v, origin=(0.0, 0.0), use_radians=True),
    )


def render_views(scene: SynthScene, n_views: int, library: AssetLibrary | None = None) -> list[SynthView]:
    """The scene seen from `n_views` cameras (`view_poses`), rendered as `generate_scene`
    renders view 0 (2x2 supersampled RGB, pixel-centre instances, ray-length depth)."""
    if n_views > 1 and any(scene.tilt):
        raise Pano3DError("--views takes level cameras; drop --roll/--pitch")
    if not scene.room_meshes:
        raise Pano3DError("this SynthScene carries no room meshes; regenerate it with generate_scene")
    lib = library or AssetLibrary.default()
    poses = view_poses(scene, n_views)
    size = scene.rgb.shape[0]
    first = SynthView(
        view_name(0, n_views), poses[0][0], poses[0][1], scene.rgb, scene.depth, scene.instance, scene.amodal
    )
    if n_views == 1:
        return [first]
    parts = _object_instances(lib, scene.objects) + [
        (m, np.eye(4), _ROOM_ID0 + k) for k, m in enumerate(scene.room_meshes)
    ]
    caster = RayCaster(parts)
    views = [first]
    for k, (c2w, height) in enumerate(poses[1:], start=1):
        result = caster.render(EquirectCamera(c2w, size), supersample=2, light=ROOM_LIGHT)
        views.append(
            SynthView(
                view_name(k, n_views),
                c2w,
                height,
                np.clip(np.round(result.rgb * 255.0), 0, 255).astype(np.uint8),
                result.depth.astype(np.float32),
                np.where(result.instance >= _ROOM_ID0, -1, result.instance).astype(np.int32),
                [_amodal_mask(lib, _in_view(p, c2w), size) for p in scene.objects],
            )
        )
    return views


def write_views(scene: SynthScene, views: list[SynthView], out: str | Path, extra: dict | None = None) -> Path:
    """Write a scene folder with every view (conventions section 7).

    One view: exactly `write_scene`'s folder. Several: view 0's files and gt.json as
    `write_scene` writes them under the stem `view_0`, then per further view its
    panorama, depth (16-bit mm PNG and float32 .npy), masks of the objects it sees with
    at least the synth's minimum visible pixels (same instance names), amodal masks of
    those; poses.json {view: c2w}; gt.json's `views` holds per view its pose, camera
    height and per instance the visible pixels and mask (null when too little shows).
    """
    if len(views) == 1:
        return write_scene(scene, out, extra=extra, view=views[0].name)
    out = Path(out)
    size = scene.rgb.shape[0]
    min_px = MIN_VISIBLE_PX_512 * (size / 512) ** 2
    table = {}
    for k, v in enumerate(views):
        seen = {}
        for i, p in enumerate(scene.objects):
            vis = v.instance == i
            n_vis = int(vis.sum())
            written = k == 0 or n_vis >= min_px
            if written and k > 0:
                for folder, mask in (("masks", vis), ("masks_amodal", v.amodal[i])):
                    (out / folder / v.name).mkdir(parents=True, exist_ok=True)
                    Image.fromarray((mask * 255).astype(np.uint8)).save(out / folder / v.name / f"{p.name}.png")
            seen[p.name] = {"visible_pixels": n_vis, "mask": f"masks/{v.name}/{p.name}.png" if written else None}
        table[v.name] = {
            "panorama": f"panoramas/{v.name}.png",
            "depth": f"depth/{v.name}.npy",
            "pose": [_r(row) for row in v.c2w],
            "camera_height": round(v.camera_height, 6),
            "instances": seen,
        }
    write_scene(scene, out, extra={**(extra or {}), "views": table}, view=views[0].name)
    for v in views[1:]:
        Image.fromarray(v.rgb).save(out / "panoramas" / f"{v.name}.png", optimize=False)
        mm = np.clip(np.round(np.nan_to_num(v.depth, posinf=0.0) * 1000.0), 0, 65535).astype(np.uint16)
        Image.fromarray(mm).save(out / "depth" / f"{v.name}.png")
        np.save(out / "depth" / f"{v.name}.npy", v.depth)
    poses = {v.name: [_r(row) for row in v.c2w] for v in views}
    (out / "poses.json").write_text(json.dumps(poses, indent=1) + "\n")
    return out
