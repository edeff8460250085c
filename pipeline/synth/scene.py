"""Seeded synthetic ground-truth rooms: layout, render, and the scene folder of
conventions section 7 (panorama, visible and amodal masks, ray-length depth, gt.json).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from PIL import Image
from shapely.geometry import Point

from pipeline.assets import AssetLibrary
from pipeline.errors import Pano3DError
from pipeline.geometry.camera import EquirectCamera
from pipeline.geometry.equirect import direction_to_lonlat, pixel_grid_lonlat, wrap_lon
from pipeline.geometry.transforms import transform_points
from pipeline.geometry.upright import level, tilt_rotation
from pipeline.render.lighting import Light
from pipeline.render.raycast import RayCaster
from pipeline.synth.layout import ROOM_TYPES, LayoutEngine, Placed, template_labels
from pipeline.synth.room import Room, random_camera_xy, random_openings, random_polygon, room_meshes

#: Bumped whenever the generator's output for a seed changes.
GENERATOR_VERSION = 1
_ROOM_ID0 = 1000
#: Minimum visible mask at 512 x 1024; scaled with the panorama area at other sizes.
MIN_VISIBLE_PX_512 = 200
#: Soft room light: mostly ambient so that textures read, a little Lambert for shape.
ROOM_LIGHT = Light(ambient=0.55, diffuse=0.45)

_PRIORITY = {  # anchors first, satellites next, things that hang or stand on others last
    "bed": 0,
    "single bed": 0,
    "bunk bed": 0,
    "sofa": 0,
    "corner sofa": 0,
    "chaise sofa": 0,
    "loveseat": 0,
    "dining table": 0,
    "round table": 0,
    "desk": 0,
    "corner desk": 0,
    "kitchen island": 0,
    "tv cabinet": 1,
    "fridge": 1,
    "stove": 1,
    "kitchen sink": 1,
    "kitchen cabinet": 1,
    "sink": 1,
    "vanity": 1,
    "bathtub": 1,
    "toilet": 1,
    "shower": 1,
    "wardrobe": 1,
}


def _priority(label: str, placement: str) -> int:
    if label in _PRIORITY:
        return _PRIORITY[label]
    return {"against-wall": 2, "floor": 3, "ceiling": 4, "wall-mounted": 5, "on-top-of": 6}.get(placement, 3)


@dataclass
class SynthScene:
    """A rendered synthetic room. Arrays are H x 2H panoramas."""

    seed: int
    room_type: str
    room: Room
    objects: list[Placed]
    rgb: np.ndarray  # (H, W, 3) uint8, anti-aliased
    depth: np.ndarray  # (H, W) float32 ray length, metres
    instance: np.ndarray  # (H, W) int32 object index into `objects`, -1 for room surfaces
    amodal: list[np.ndarray]  # per object (H, W) bool: the full silhouette, occluders removed
    requested: list[str]  # labels asked for (some may not have fitted or been visible)
    room_meshes: list[trimesh.Trimesh] = field(default_factory=list)  # floor, ceiling, walls, openings (world)
    tilt: tuple[float, float] = (0.0, 0.0)  # camera (roll, pitch) degrees, pipeline.geometry.upright's frames


def _object_instances(lib: AssetLibrary, objects: list[Placed]):
    return [(lib.load(p.asset), p.T, k) for k, p in enumerate(objects)]


def _amodal_mask(lib: AssetLibrary, p: Placed, H: int) -> np.ndarray:
    """Silhouette of one object alone, ray-cast only inside its angular bounding box."""
    mesh = lib.load(p.asset)
    pts = transform_points(p.T, mesh.vertices)
    # Longitude is monotonic along any straight edge, so the vertices bound it exactly;
    # latitude is not (an edge dips lowest where it passes closest), so bound it with
    # the box: its height range seen at the footprint's nearest and farthest distances.
    lon, _ = direction_to_lonlat(pts)
    c = math.atan2(p.centre[0], p.centre[1])
    rel = wrap_lon(lon - c)
    d_min = p.footprint.distance(Point(0.0, 0.0))
    d_max = float(np.linalg.norm(np.asarray(p.footprint.exterior.coords), axis=1).max())
    lat_lo = math.atan2(p.z0, d_min if p.z0 < 0 else d_max)
    lat_hi = math.atan2(p.z1, d_min if p.z1 > 0 else d_max)
    lon_c, lat_c = pixel_grid_lonlat(H)
    W = 2 * H
    pad = 2 * math.pi / H
    cols = np.nonzero(np.abs(wrap_lon(lon_c - c) - (rel.min() + rel.max()) / 2) <= (rel.max() - rel.min()) / 2 + pad)[0]
    rows = np.nonzero((lat_c >= lat_lo - pad) & (lat_c <= lat_hi + pad))[0]
    out = np.zeros((H, W), bool)
    if len(cols) == 0 or len(rows) == 0:
        return out
    lo, la = np.meshgrid(lon_c[cols], lat_c[rows])
    d = np.stack([np.cos(la) * np.sin(lo), np.cos(la) * np.cos(lo), np.sin(la)], -1).reshape(-1, 3)
    hits = RayCaster([(mesh, p.T, 0)]).intersect(np.zeros_like(d), d)
    out[np.ix_(rows, cols)] = (hits.face >= 0).reshape(len(rows), len(cols))
    return out


def generate_scene(
    seed: int,
    room_type: str | None = None,
    n_objects: int = 8,
    size: int = 512,
    labels: list[str] | None = None,
    library: AssetLibrary | None = None,
    roll: float = 0.0,
    pitch: float = 0.0,
) -> SynthScene:
    """A furnished room for `seed`: same seed and arguments, same scene.

    room_type: one of ROOM_TYPES (random when None). labels: exact objects to place
    (text-to-scene); otherwise `n_objects` drawn from the room type's template.
    size: panorama height H (W = 2H). roll, pitch: degrees of a tilted camera
    (`pipeline.geometry.upright.tilt_rotation`); the room, objects and gt stay level,
    the panorama, depth and masks are the tilted camera's. The tilt draws nothing from
    the seed's stream: a tilted scene is its level twin seen from a turned camera.
    """
    if room_type is not None and room_type not in ROOM_TYPES:
        raise Pano3DError(f"unknown room type {room_type!r}; choose one of {', '.join(ROOM_TYPES)}")
    if size < 64:
        raise Pano3DError(f"--size {size} is too small; use at least 64 (panorama height in pixels)")
    lib = library or AssetLibrary.default()
    rng = np.random.default_rng(seed)
    room_type = room_type or str(rng.choice(ROOM_TYPES))
    l_shaped = bool(rng.random() < 0.35)
    local = random_polygon(rng, l_shaped)
    cam_xy = random_camera_xy(rng, local)
    camera_height = float(rng.uniform(1.4, 1.7))
    height = float(rng.uniform(2.4, 3.2))
    room = Room(local - cam_xy, height, camera_height)
    room = Room(room.polygon, height, camera_height, random_openings(rng, room))
    keep_out = []
    walls = room.walls()
    from shapely.geometry import Polygon as _Poly

    for kind, wi, centre, width, _, _ in room.openings:
        if kind == "door":
            a, b, n = walls[wi]
            d = (b - a) / np.linalg.norm(b - a)
            p0, p1 = a + d * (centre - width / 2), a + d * (centre + width / 2)
            keep_out.append(_Poly([p0, p1, p1 + n * 0.9, p0 + n * 0.9]))
    requested = list(labels) if labels is not None else template_labels(room_type, n_objects, rng)
    engine = LayoutEngine(room, lib, rng, keep_out)
    order = sorted(range(len(requested)), key=lambda i: (_priority(requested[i], _placement_of(lib, requested[i])), i))
    for i in order:
        engine.place(requested[i])

    room_parts = [(m, np.eye(4), _ROOM_ID0 + k) for k, m in enumerate(room_meshes(room, rng))]
    min_px = MIN_VISIBLE_PX_512 * (size / 512) ** 2
    # Decide visibility on pixel-centre rays alone (cheap), from the level camera (a
    # tilted twin keeps the same objects); shade only the final scene.
    _, dirs = EquirectCamera(np.eye(4), size).world_rays(np.float32)
    dirs = dirs.reshape(-1, 3)
    origins = np.zeros_like(dirs)
    for _ in range(4):
        objects = list(engine.placed)
        caster = RayCaster(_object_instances(lib, objects) + room_parts)
        hits = caster.intersect(origins, dirs)
        ids = caster.scene.face_instance[hits.face[hits.face >= 0]]
        visible = np.bincount(ids[ids < _ROOM_ID0], minlength=len(objects))
        drop = {objects[k].name for k in range(len(objects)) if visible[k] < min_px}
        if not drop:
            break
        engine.remove(drop)
    objects = list(engine.placed)
    caster = RayCaster(_object_instances(lib, objects) + room_parts)
    c2w = np.eye(4)
    c2w[:3, :3] = tilt_rotation(roll, pitch)
    result = caster.render(EquirectCamera(c2w, size), supersample=2, light=ROOM_LIGHT)
    instance = np.where(result.instance >= _ROOM_ID0, -1, result.instance).astype(np.int32)
    rgb = np.clip(np.round(result.rgb * 255.0), 0, 255).astype(np.uint8)
    amodal = [_amodal_mask(lib, p, size) for p in objects]
    if roll or pitch:
        # The level silhouettes seen from the tilted camera: pixel d reads the level mask at C d.
        amodal = [level(m, c2w[:3, :3].T, interp="nearest") for m in amodal]
    return SynthScene(
        seed,
        room_type,
        room,
        objects,
        rgb,
        result.depth.astype(np.float32),
        instance,
        amodal,
        requested,
        [m for m, _, _ in room_parts],
        (float(roll), float(pitch)),
    )


def render_empty_room(scene: SynthScene) -> tuple[np.ndarray, np.ndarray]:
    """The scene's room without its furniture, rendered exactly as `generate_scene`
    renders the furnished one (same camera, light and supersampling): (H, 2H, 3) uint8
    panorama and (H, 2H) float32 ray-length depth. Ground truth for background
    inpainting and background depth; pixels no object covers match `scene.rgb`."""
    if not scene.room_meshes:
        raise Pano3DError("this SynthScene carries no room meshes; regenerate it with generate_scene")
    parts = [(m, np.eye(4), _ROOM_ID0 + k) for k, m in enumerate(scene.room_meshes)]
    c2w = np.eye(4)
    c2w[:3, :3] = tilt_rotation(*scene.tilt)
    result = RayCaster(parts).render(EquirectCamera(c2w, scene.rgb.shape[0]), supersample=2, light=ROOM_LIGHT)
    rgb = np.clip(np.round(result.rgb * 255.0), 0, 255).astype(np.uint8)
    return rgb, result.depth.astype(np.float32)


def _placement_of(lib: AssetLibrary, label: str) -> str:
    ids = lib.find(label)
    return lib.entry(ids[0]).placement if ids else "floor"


def _r(x, nd=6):
    return [round(float(v), nd) for v in np.asarray(x).ravel()]


def write_scene(
    scene: SynthScene, out: str | Path, extra: dict | None = None, empty_room: bool = False, view: str = "pano"
) -> Path:
    """Write the scene folder (conventions section 7) and gt.json; returns its path.

    view: the file stem of the panorama, its masks and depth (`pipeline.synth.views`
    names the reference view of a multi-view room `view_0`).

    empty_room: also write `empty/pano.png` and `empty/depth.npy` (`render_empty_room`),
    the furniture-free ground truth of the background benchmarks; the other files are
    the same with or without it.
    """
    out = Path(out)
    (out / "panoramas").mkdir(parents=True, exist_ok=True)
    (out / "masks" / view).mkdir(parents=True, exist_ok=True)
    (out / "masks_amodal" / view).mkdir(parents=True, exist_ok=True)
    (out / "depth").mkdir(parents=True, exist_ok=True)
    Image.fromarray(scene.rgb).save(out / "panoramas" / f"{view}.png", optimize=False)
    mm = np.clip(np.round(np.nan_to_num(scene.depth, posinf=0.0) * 1000.0), 0, 65535).astype(np.uint16)
    Image.fromarray(mm).save(out / "depth" / f"{view}.png")
    np.save(out / "depth" / f"{view}.npy", scene.depth.astype(np.float32))
    instances = []
    for k, p in enumerate(scene.objects):
        vis = scene.instance == k
        Image.fromarray((vis * 255).astype(np.uint8)).save(out / "masks" / view / f"{p.name}.png")
        Image.fromarray((scene.amodal[k] * 255).astype(np.uint8)).save(out / "masks_amodal" / view / f"{p.name}.png")
        n_vis = int(vis.sum())
        n_full = int(scene.amodal[k].sum())
        instances.append(
            {
                "name": p.name,
                "asset": p.asset,
                "label": p.label,
                "T": [_r(row) for row in p.T],
                "box": {"centre": _r(p.centre), "extents": _r(p.extents), "yaw": round(float(p.yaw), 6)},
                "support": p.support,
                "visible_pixels": n_vis,
                "occluded_fraction": round(1.0 - n_vis / n_full, 6) if n_full else 0.0,
                "mask": f"masks/{view}/{p.name}.png",
                "amodal_mask": f"masks_amodal/{view}/{p.name}.png",
            }
        )
    gt = {
        "format": "pano3d-synth",
        "generator_version": GENERATOR_VERSION,
        "seed": scene.seed,
        "room_type": scene.room_type,
        "panorama": f"panoramas/{view}.png",
        "size": [int(scene.rgb.shape[0]), int(scene.rgb.shape[1])],
        "camera_height": round(scene.room.camera_height, 6),
        **({"camera_tilt": {"roll_deg": scene.tilt[0], "pitch_deg": scene.tilt[1]}} if any(scene.tilt) else {}),
        "room": {
            "polygon": [_r(c) for c in scene.room.polygon],
            "height": round(scene.room.height, 6),
            "openings": [
                {
                    "kind": k,
                    "wall": w,
                    "centre": round(c, 6),
                    "width": round(wd, 6),
                    "z0": round(z0, 6),
                    "z1": round(z1, 6),
                }
                for k, w, c, wd, z0, z1 in scene.room.openings
            ],
        },
        "requested": scene.requested,
        "instances": instances,
    }
    if extra:
        gt.update(extra)
    (out / "gt.json").write_text(json.dumps(gt, indent=1) + "\n")
    if empty_room:
        (out / "empty").mkdir(exist_ok=True)
        rgb, depth = render_empty_room(scene)
        Image.fromarray(rgb).save(out / "empty" / "pano.png", optimize=False)
        np.save(out / "empty" / "depth.npy", depth)
    return out


#: Layout attempts (sub-seeds) for a prompt before settling for the best partial room.
PROMPT_ATTEMPTS = 6


def scene_from_prompt(
    prompt: str, seed: int, size: int = 512, library: AssetLibrary | None = None
) -> tuple[SynthScene, dict]:
    """Text-to-scene on the CPU: parse the prompt, then render a room with exactly those
    objects. Tries a few seeded layouts and keeps the first where everything fits and
    is visible (else the one that placed the most). Returns the scene and the parse."""
    from pipeline.synth.text import layout_from_text

    lib = library or AssetLibrary.default()
    layout = layout_from_text(prompt, lib)
    labels = [label for label, count in layout.objects for _ in range(count)]
    if not labels:
        raise Pano3DError(
            f"the prompt names no object the library has; words not understood: "
            f"{', '.join(layout.unknown_words) or '(none)'}"
        )
    best: SynthScene | None = None
    for attempt in range(PROMPT_ATTEMPTS):
        scene = generate_scene(
            seed * PROMPT_ATTEMPTS + attempt, room_type=layout.room_type, size=size, labels=labels, library=lib
        )
        if best is None or len(scene.objects) > len(best.objects):
            best = scene
        if len(scene.objects) == len(labels):
            break
    assert best is not None  # PROMPT_ATTEMPTS >= 1
    placed = [p.label for p in best.objects]
    not_placed = list(labels)
    for label in placed:
        not_placed.remove(label)
    parsed: dict[str, Any] = {
        "room_type": layout.room_type,
        "objects": [list(o) for o in layout.objects],
        "labels": labels,
        "unknown_words": layout.unknown_words,
        "not_placed": not_placed,
    }
    return best, parsed
