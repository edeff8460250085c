"""`export_scene`: every file of a composed scene in one output folder.

    scene.glb                  placed objects (one node each) + room node (glTF axes)
    objects/<stem>.glb         one placed object, same node convention
    objects/<stem>.ply         its Gaussians (export axes), with export.object_plys only: they
                               are in scene.ply, and a second copy doubled the job's files
    scene.ply                  every Gaussian of the scene, once: the background's first (when
                               there are any), then each placed object's in transforms.json's
                               order; transforms.json's `scene_ply` gives each part's rows
    transforms.json            every object, placed and failed (docs/transforms.schema.json)
    preview/overlay.png        input masks and re-rendered silhouettes, one colour per object
    preview/render_panorama.png  the composed scene re-rendered from the panorama centre
    preview/topdown.png        floor plan
    preview/background.png     the inpainted panorama, when there is one
    preview/novel_view.png     scene.ply's Gaussians rendered from a top corner of the room,
                               looking at the placed objects (`viewpoint.objects_camera`; without
                               objects 1 m from the panorama centre, `pipeline.background.preview`;
                               objects thinned for speed), when there are background Gaussians

transforms.json and every placed object carry the diagnostics of `diagnostics.diagnose`
(support, warnings, the scene's summary), computed after the silhouettes' mask IoU.

<stem> is the instance name with characters outside [A-Za-z0-9._-] replaced by "_"
(names come from user files: this keeps every path inside objects/); transforms.json
maps each instance to its files.

Object Gaussians are the asset's own (moved by T) when the generator made some, else
sampled from the placed mesh (`gaussians_from_mesh`, seed = the object's index, so
re-exports are identical) at `object_gaussians_per_pixel` of its size on screen
(`splats.screen_density`), all sampled objects within `max_scene_gaussians` together
(`sampled_counts`). Sets of different SH degrees are raised to the highest degree so
scene.ply holds them all.

One file, not a background.ply beside it: splat viewers (SuperSplat, Spark, Blender's
3DGS add-ons) open one PLY as the scene, and a separate background file repeated 60 % of
scene.ply's bytes. A part is a run of fixed-size rows, so a reader that wants only the
background (the web viewer, which shows the objects as meshes) reads the header and the
first `scene_ply.background[1]` rows: an HTTP byte range of scene.ply.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from pipeline.background.preview import novel_view
from pipeline.config import ExportConfig
from pipeline.errors import Pano3DError
from pipeline.export.diagnostics import diagnose
from pipeline.export.glb import check_transform, write_object_glb, write_scene_glb
from pipeline.export.ply import write_ply
from pipeline.export.previews import SceneCaster, mask_iou, overlay_image, shown_objects, topdown_image
from pipeline.export.splats import empty_gaussians, gaussian_count, gaussians_from_mesh, raise_degree, screen_density
from pipeline.export.transforms_file import write_transforms
from pipeline.export.viewpoint import objects_camera
from pipeline.forking import Forked, can_fork
from pipeline.geometry.boxes import oriented_box_of_mesh
from pipeline.geometry.gaussians import Gaussians, transform_gaussians
from pipeline.scene import ObjectResult, SceneInputs, SceneResult


def file_stems(names: list[str]) -> dict[str, str]:
    """Instance name -> a safe, unique file stem."""
    stems: dict[str, str] = {}
    used: set[str] = set()
    for k, name in enumerate(names):
        stem = re.sub(r"[^A-Za-z0-9._-]", "_", name).lstrip(".") or "object"
        if stem in used:
            stem = f"{stem}-{k}"
        used.add(stem)
        stems[name] = stem
    return stems


def object_gaussians(obj: ObjectResult, index: int, config: ExportConfig, height: int, count: int) -> Gaussians:
    """World-frame Gaussians of a placed object (see the module docstring): its asset's
    own, or `count` (`sampled_counts`) sampled on its mesh."""
    T = check_transform(obj.T, obj.name)
    asset = obj.asset
    if asset is not None and asset.gaussians is not None:
        return transform_gaussians(asset.gaussians, T)
    if asset is None or asset.mesh is None:
        raise Pano3DError(f"object {obj.name!r} is placed but its asset has neither a mesh nor Gaussians")
    density = screen_density(asset.mesh, T, height, config.object_gaussians_per_pixel)
    return gaussians_from_mesh(asset.mesh, T, density, count, seed=index)


def sampled_counts(placed: list[tuple[int, ObjectResult]], config: ExportConfig, height: int) -> dict[int, int]:
    """{object index: Gaussians to sample} for the placed objects sampled from their mesh:
    each one's own count (`config.object_gaussians_per_pixel` at its size on screen in a
    panorama `height` rows tall, `splats.screen_density`; capped at
    `config.max_object_gaussians`), all thinned by one factor when they add up to more than
    `config.max_scene_gaussians` (so the total stays within it, give or take one per object)."""
    counts = {}
    for k, o in placed:
        if o.asset is None or o.asset.gaussians is not None or o.asset.mesh is None:
            continue
        T = check_transform(o.T, o.name)
        density = screen_density(o.asset.mesh, T, height, config.object_gaussians_per_pixel)
        counts[k] = gaussian_count(o.asset.mesh, T, density, config.max_object_gaussians)
    total = sum(counts.values())
    if total <= config.max_scene_gaussians:
        return counts
    share = config.max_scene_gaussians / total
    return {k: max(1, int(n * share)) for k, n in counts.items()}


def merge_gaussians(parts: list[Gaussians]) -> Gaussians:
    """One set from several, at the highest SH degree among them."""
    if not parts:
        return empty_gaussians()
    degree = max(p.degree for p in parts)
    return Gaussians.concatenate([raise_degree(p, degree) for p in parts])


def scene_ply_rows(background: int | None, objects: dict[str, int]) -> dict[str, Any]:
    """transforms.json's `scene_ply`: {count, background: [start, stop) or None,
    objects: {name: [start, stop)}} rows of scene.ply, from the background's count (None:
    no background) and each object's, in file order (background first)."""
    start = background or 0
    spans: dict[str, list[int]] = {}
    for name, n in objects.items():
        spans[name] = [start, start + n]
        start += n
    return {"count": start, "background": None if background is None else [0, background], "objects": spans}


def _same_degree(a: Gaussians, b: Gaussians | None) -> tuple[Gaussians, Gaussians | None]:
    """Two sets raised to their common (highest) SH degree (b may be None)."""
    if b is None:
        return a, None
    degree = max(a.degree, b.degree)
    return raise_degree(a, degree), raise_degree(b, degree)


def _save_png(image: np.ndarray, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    # zlib level 1: the 8-object room's five previews encode in 0.12 s of CPU instead of
    # 0.49 s at Pillow's default 6, for 1.57 MB instead of 1.31 MB.
    Image.fromarray(image).save(path, compress_level=1)
    return path


def export_scene(
    result: SceneResult, inputs: SceneInputs, out_dir: str | Path, config: ExportConfig, processes: int = 1
) -> dict[str, str]:
    """Write every file of the module docstring into out_dir and set each placed
    object's `mask_iou` (input mask vs. its re-rendered visible silhouette at the
    panorama's resolution). Returns {relative name: absolute path}. processes: above 1,
    the novel view (the costliest preview: 1 s of the 8-object room's 2.3 s) renders in a
    forked process (`pipeline.forking`) while this one writes the other files."""
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, str] = {}

    def keep(path: Path) -> None:
        written[path.relative_to(out).as_posix()] = str(path)

    caster = SceneCaster.of(result)
    instances, shaded = caster.views(inputs.panorama.height, shaded=config.previews)
    masks = {i.name: i.mask for i in inputs.instances}
    for k, obj in shown_objects(result):
        if masks.get(obj.name) is not None:
            obj.mask_iou = mask_iou(np.asarray(masks[obj.name], bool), instances == k)
    diagnose(result)  # per-object warnings and the scene summary, before transforms.json is written

    placed = [(k, o) for k, o in enumerate(result.objects) if o.status == "placed"]
    stems = file_stems([o.name for o in result.objects])
    files: dict[str, dict[str, str]] = {}
    splats: list[Gaussians] = []
    names: list[str] = []
    counts = sampled_counts(placed, config, inputs.panorama.height)
    for k, obj in placed:
        entry = files.setdefault(obj.name, {})
        if obj.asset is not None and obj.asset.mesh is not None:
            path = write_object_glb(obj, out / "objects" / f"{stems[obj.name]}.glb")
            keep(path)
            entry["glb"] = path.relative_to(out).as_posix()
        g = object_gaussians(obj, k, config, inputs.panorama.height, counts.get(k, 0))
        splats.append(g)
        names.append(obj.name)
        if config.object_plys:
            path = write_ply(g, out / "objects" / f"{stems[obj.name]}.ply", config.ply_axes)
            keep(path)
            entry["ply"] = path.relative_to(out).as_posix()

    background = result.background.gaussians

    def novel_png(_: int = 0) -> Path:
        assert background is not None
        objects = merge_gaussians(splats) if splats else None
        shown = [oriented_box_of_mesh(o.asset_mesh(), o.world_T()) for _, o in shown_objects(result)]
        camera = objects_camera(result.background.layout, shown, result.camera_height)
        view = novel_view(*_same_degree(background, objects), result.background.layout, camera=camera)
        return _save_png(view, out / "preview" / "novel_view.png")

    with ExitStack() as stack:
        novel: Iterator[Path] = iter(())
        if config.previews and background is not None:
            forked = processes > 1 and can_fork()
            novel = stack.enter_context(Forked(novel_png, 1, 1)).results() if forked else map(novel_png, [0])
        keep(write_scene_glb(result.objects, out / "scene.glb", result.background.mesh))
        parts = ([background] if background is not None else []) + splats
        keep(write_ply(merge_gaussians(parts), out / "scene.ply", config.ply_axes))
        rows = scene_ply_rows(None if background is None else len(background), dict(zip(names, map(len, splats))))
        keep(write_transforms(result, out / "transforms.json", config.ply_axes, files, rows))

        if config.previews:
            keep(_save_png(overlay_image(result, inputs, instances), out / "preview" / "overlay.png"))
            assert shaded is not None
            keep(_save_png(shaded, out / "preview" / "render_panorama.png"))
            keep(_save_png(topdown_image(result), out / "preview" / "topdown.png"))
            if result.background.inpainted is not None:
                keep(_save_png(result.background.inpainted, out / "preview" / "background.png"))
        for path in novel:
            keep(path)
    return written
