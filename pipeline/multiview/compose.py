"""One scene from several panoramas of one room (issue 24, items 3 and 4).

1. Poses and camera heights: `views.load_poses` (poses.json, else registration to the
   reference view, the first in sorted order, whose frame is the scene's world frame).
   The views must stand on one floor at one scale (a view whose floor prior assumed
   a camera 10 % too high puts every object 10 % too far from that camera, which the
   other view contradicts). Heights known from the config or gt.json are used; a view
   without one runs its depth stage first (`<workdir>/<view>-height/`) to measure it,
   and `shared_heights` makes them agree: given poses fix the height differences, so
   one reference height (the mean over the views) gives every view's, scaled by the
   floor sweep against the given baselines (`floor_scale`); registered poses, metric
   in the heights registration assumed, are scaled to the measured ones.
   Each view then runs with its shared height.
2. Each view runs the single-view stages up to the background (`Pipeline.run_stages`,
   checkpointed in `<workdir>/<view>/`, so a rerun resumes them), in three passes so
   that each instance's asset is generated once: every view to its crops; then each
   view generates the instances whose asset view it is (`asset_views`: the view where
   the mask covers the largest solid angle, among those with a crop; a crop refused,
   e.g. over the 120-degree limit, does not count; where that view's generator fails,
   the next one generates it); then every view runs on, the other views' assets given
   before its align stage (`asset_for_view`), so its own placement of them is a
   hypothesis of step 3.
3. Fused objects (`fuse_objects`): one object per instance name, with the asset of its
   asset view. Every view whose crop of it exists gives an `AlignTarget`, brought into
   the reference frame; the hypotheses are each view's placement (refined when the
   refine stage ran) mapped there, bounded to the label's size range; the render-compare
   objective summed over the targets (`objective.evaluate_views`) ranks them and the
   best `align.keep` are fitted with Adam on it (`align.iterations`). So a view where the
   object is occluded or cut off is helped by one where it is not. The history is the
   asset view's (mapped to the reference frame) plus a "fuse" step. When nothing metric
   was given (registered poses, every height measured by the floor prior, no depth), the
   fused objects' sizes against their labels' size ranges correct the scale the heights
   gave (`scale.object_scale`), and every length of the views and objects is multiplied
   by that factor (`scaled_run`, `scale.scaled_object`: a "scale" step); transforms.json's
   `views.scale` says where the scale came from.
4. One room (`merge_backgrounds`): the union of the views' floor polygons in the
   reference frame (the reference's alone, with a warning, when they do not overlap);
   background Gaussians from every view, each kept only when its view's camera is the
   nearest camera to it (nearer view wins; occlusion by the room is not tested); the
   reference view's inpainted panorama, and the room mesh of the merged layout
   textured with it.
5. Physics, compose and export on the fused state, with transforms.json's `views`
   (`views_entry`) and each further view's previews in preview/views/<view>/ (the
   reference view's are preview/'s own).

The fused steps (3-5) are not checkpointed: a rerun repeats them (seconds).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from pipeline.config import PipelineConfig
from pipeline.errors import Pano3DError
from pipeline.io.boxes import load_view_boxes
from pipeline.multiview.scale import ScaleEvidence, heights_sigma, object_scale, scaled_background, scaled_object
from pipeline.multiview.views import MultiViewFolder, ViewFiles, load_poses, scan_views
from pipeline.progress import ProgressCallback, ProgressEvent
from pipeline.scene import Asset, Background, CropView, Layout, ObjectResult, SceneInputs, SceneResult, StageStep
from pipeline.stages.base import PipelineState, StageContext

#: The stage the per-view runs stop after; physics, compose and export run once, fused.
PER_VIEW_UNTIL = "background"


@dataclass
class ViewRun:
    """One view's single-view run: its files, pose (c2w in the reference frame), inputs
    and the state after `PER_VIEW_UNTIL`."""

    view: ViewFiles
    pose: np.ndarray
    inputs: SceneInputs
    state: PipelineState


def read_view_boxes(folder: MultiViewFolder) -> dict[str, dict]:
    """boxes.json of a multi-view folder (`pipeline.io.boxes.load_view_boxes`); {} without one."""
    path = folder.root / "boxes.json"
    return load_view_boxes(path, folder.names) if path.is_file() else {}


def view_inputs(
    view: ViewFiles, boxes: dict | None, config: PipelineConfig, scratch: Path, gt: dict | None = None
) -> SceneInputs:
    """One view's SceneInputs: its panorama, masks/<view>/ (else its boxes.json entry,
    written to `scratch` for the box reader), its depth, its camera height when known,
    and the folder's gt.json (synthetic rooms: the `gt` depth backend reads it)."""
    from pipeline.io import load_inputs

    source: dict[str, str] = {}
    if view.masks is not None:
        source["masks"] = str(view.masks)
    elif boxes:
        scratch.mkdir(parents=True, exist_ok=True)
        (scratch / "boxes.json").write_text(json.dumps(boxes))
        source["boxes"] = str(scratch / "boxes.json")
    elif not config.segment.detects:
        raise Pano3DError(
            f"view '{view.name}' has neither masks/{view.name}/ nor an entry in boxes.json; give one PNG per "
            f"instance in masks/{view.name}/ (the same instance names in every view) or its box prompts"
        )
    inputs = load_inputs(
        str(view.panorama),
        depth=view.depth,
        config=config.inputs,
        detect=config.segment.detects,
        **source,  # type: ignore[arg-type]
    )
    inputs.panorama.name = view.name
    inputs.camera_height = view.camera_height
    inputs.gt = gt
    inputs.warnings = [f"{view.name}: {w}" for w in inputs.warnings]
    return inputs


#: Views nearer than this (m, horizontally) to the reference tell too little of the floor's scale.
MIN_SCALE_BASELINE = 0.5


def floor_scale(
    folder: MultiViewFolder, poses: dict[str, np.ndarray], heights: dict[str, float], config: PipelineConfig
) -> float:
    """How much the camera heights `heights` must be scaled for the floor to agree with
    the given poses' metric baselines: registration's floor sweep (`register_pair`) finds
    the baseline the images imply at those heights, which scales with them, so the
    given baseline over the found one is the factor (the median over the further views;
    1 where no view registers)."""
    from pipeline.io.panorama import read_panorama
    from pipeline.multiview.register import register_pair

    def rgb(view: ViewFiles) -> np.ndarray:
        return read_panorama(view.panorama, aspect_tolerance=config.inputs.aspect_tolerance)[0].rgb

    ref = folder.views[0]
    factors = []
    for v in folder.views[1:]:
        given = float(np.linalg.norm(poses[v.name][:2, 3]))
        if given < MIN_SCALE_BASELINE:
            continue
        try:
            reg = register_pair(
                rgb(ref),
                rgb(v),
                heights[ref.name],
                heights[v.name],
                config.registration,
                (ref.name, v.name),
                config.seed,
            )
        except Pano3DError:
            continue  # too little floor texture: the measured heights stand
        found = float(np.linalg.norm(reg.c2w[:2, 3]))
        if found > 1e-3:
            factors.append(given / found)
    return float(np.median(factors)) if factors else 1.0


def shared_heights(
    folder: MultiViewFolder,
    poses: dict[str, np.ndarray],
    registered: bool,
    found: dict[str, float],
    config: PipelineConfig,
) -> tuple[dict[str, float], dict[str, np.ndarray]]:
    """Every view's camera height and pose, agreeing on one floor (module docstring, 1).

    found: the heights the views' depth stages measured where none was known. Given
    poses fix the height differences (a level camera's z): one reference height, the
    mean of (height - z) over the views, gives every view's, and their metric baselines
    correct its scale where the floor between the views shows enough (`floor_scale`). Registered poses are metric
    in the heights registration assumed (`load_poses`: the reference's `view_height`, else
    `default_camera_height`; a further view's own where known, else the reference's plus
    its registered z): they are scaled by the measured heights' mean over the assumed ones
    (1 when every height is known), and their z set to the difference of the heights, so
    that one scale holds for the poses and every view's floor. Known heights (config,
    gt.json) stay as they are.
    """
    from pipeline.io.panorama import read_panorama
    from pipeline.multiview.views import view_height

    known = {v.name: float(h) for v in folder.views if (h := config.camera_height or v.camera_height)}
    measured = known | found
    if not registered:
        if not found:
            return known, poses
        z = {n: float(p[2, 3]) for n, p in poses.items()}
        h0 = float(np.mean([measured[n] - z[n] for n in folder.names]))
        h0 *= floor_scale(folder, poses, {n: h0 + z[n] for n in folder.names}, config)
        return {n: known.get(n, h0 + z[n]) for n in folder.names}, poses
    assumed: dict[str, float] = {}
    for v in folder.views:
        shape = read_panorama(v.panorama, aspect_tolerance=config.inputs.aspect_tolerance)[0].rgb.shape[:2]
        h = view_height(v, shape, config)
        if h is None:  # as registration took it: the reference's the default, a further view's from its z
            ref = assumed.get(folder.names[0])
            h = config.default_camera_height if ref is None else ref + float(poses[v.name][2, 3])
        assumed[v.name] = h
    k = float(np.mean([measured[n] for n in folder.names]) / np.mean([assumed[n] for n in folder.names]))
    heights = {n: known.get(n, assumed[n] * k) for n in folder.names}
    scaled = {}
    for n, p in poses.items():
        q = np.array(p, dtype=np.float64)
        q[:3, 3] *= k
        q[2, 3] = heights[n] - heights[folder.names[0]]  # level cameras: z is the height difference
        scaled[n] = q
    return heights, scaled


def visible_area(mask: np.ndarray) -> float:
    """Solid angle (sr) an equirectangular (H, 2H) mask covers."""
    H = mask.shape[0]
    lat = (0.5 - (np.arange(H) + 0.5) / H) * np.pi
    return float((np.asarray(mask, bool).sum(axis=1) * np.cos(lat)).sum() * (np.pi / H) ** 2)


def target_in_frame(target, pose: np.ndarray):
    """An AlignTarget of a view moved into the reference frame by the view's level c2w `pose`."""
    import torch

    from pipeline.geometry.camera import PinholeCamera

    R = torch.as_tensor(pose[:3, :3], dtype=torch.float32, device=target.device)
    t = torch.as_tensor(pose[:3, 3], dtype=torch.float32, device=target.device)

    def move(p):
        return None if p is None else p @ R.T + t

    camera = PinholeCamera(target.camera.K, pose @ target.camera.c2w, target.camera.width, target.camera.height)
    bottom = None if target.bottom_z is None else float(target.bottom_z + pose[2, 3])
    return replace(target, camera=camera, points=move(target.points), contacts=move(target.contacts), bottom_z=bottom)


def _mask_of(state: PipelineState, name: str) -> np.ndarray | None:
    return next((i.mask for i in state.inputs.instances if i.name == name and i.mask is not None), None)


def _has_mesh(state: PipelineState, name: str) -> bool:
    obj = state.objects.get(name)
    return obj is not None and obj.asset is not None and obj.asset.mesh is not None


def _candidates(state: PipelineState, name: str) -> list[Asset]:
    """The instance's candidates, best first (a generator that ranks none, e.g. the
    oracle, made its one asset)."""
    asset = state.objects[name].asset
    return state.candidates.get(name) or ([asset] if asset is not None else [])


def asset_for_view(asset: Asset, crop: CropView, pose: np.ndarray, other: CropView, other_pose: np.ndarray) -> Asset:
    """An asset generated from `crop` of the view at level c2w `pose`, for the view at
    `other_pose` whose crop of the instance is `other`: its hints that depend on the
    camera (the yaw the crop sees it from, a placement) are moved into that view's frame;
    the mesh is the same object."""
    from pipeline.generators.base import HINT_T, HINT_YAW, object_yaw
    from pipeline.geometry.transforms import yaw_of

    hints = dict(asset.hints)
    if HINT_YAW in hints:
        world = object_yaw(crop, float(hints[HINT_YAW])) + yaw_of(pose[:3, :3]) - yaw_of(other_pose[:3, :3])
        hints[HINT_YAW] = float(np.degrees(world)) + other.lon_deg
    if HINT_T in hints:
        hints[HINT_T] = np.linalg.inv(other_pose) @ pose @ np.asarray(hints[HINT_T], dtype=np.float64)
    return replace(asset, hints=hints)


def asset_views(states: list[PipelineState]) -> dict[str, list[int]]:
    """Per instance name, the views (indices into `states`, after their crops stage) that
    may give its asset, the one where its mask covers the largest solid angle first: a
    view whose crop was refused (e.g. over the 120-degree limit) or that failed the
    object earlier has none to generate from."""
    names = list(dict.fromkeys(n for s in states for n in s.objects))
    ranked = {}
    for name in names:
        areas = []
        for k, s in enumerate(states):
            obj = s.objects.get(name)
            mask = _mask_of(s, name)
            if obj is not None and obj.status != "failed" and name in s.crops and mask is not None:
                areas.append((visible_area(mask), k))
        # the first of equal areas wins, as max() over the views in order does
        ranked[name] = [k for _, k in sorted(areas, key=lambda a: (-a[0], a[1]))]
    return ranked


def fuse_objects(
    runs: list[ViewRun], owners: dict[str, int], config: PipelineConfig, ctx: StageContext
) -> dict[str, ObjectResult]:
    """One ObjectResult per instance name across the views, in the reference frame
    (module docstring, 3), each with the asset of its view in `owners` (`asset_views`'
    first that generated one); `ctx` gives device, library, progress and cancellation."""
    names = list(dict.fromkeys(n for r in runs for n in r.state.objects))
    fused: dict[str, ObjectResult] = {}
    for k, name in enumerate(names):
        ctx.check_cancel()
        ctx.report(k / max(len(names), 1), name, k, len(names))
        t0 = time.perf_counter()
        seen = [r for r in runs if name in r.state.objects]
        try:
            owner = runs[owners[name]] if name in owners else None
            fused[name] = _fuse_one(name, seen, owner, config, ctx)
        except Pano3DError as exc:
            obj = ObjectResult(name, seen[0].state.objects[name].label)
            obj.fail("fuse", str(exc))
            fused[name] = obj
        seconds: dict[str, float] = {}
        for r in seen:
            for stage, s in r.state.objects[name].seconds.items():
                seconds[stage] = round(seconds.get(stage, 0.0) + s, 4)
        fused[name].seconds = seconds | {"fuse": round(time.perf_counter() - t0, 4)}
    return fused


def _fuse_one(
    name: str, seen: list[ViewRun], best: ViewRun | None, config: PipelineConfig, ctx: StageContext
) -> ObjectResult:
    import torch

    from pipeline.align.bounds import bound_transform
    from pipeline.align.fit import Steps, fit
    from pipeline.align.hypotheses import local_extents
    from pipeline.align.objective import evaluate_views
    from pipeline.align.render_compare import weights_for
    from pipeline.render.soft import SoftPose, soft_samples
    from pipeline.stages.align import Targets

    eligible = [
        r for r in seen if name in r.state.crops and _has_mesh(r.state, name) and _mask_of(r.state, name) is not None
    ]
    if best is None or not eligible:
        errors = [f"{r.view.name}: {r.state.objects[name].error}" for r in seen if r.state.objects[name].error]
        raise Pano3DError("no view has a crop and an asset of it (" + ("; ".join(errors) or "no error given") + ")")
    own = best.state.objects[name]
    asset = own.asset
    assert asset is not None and asset.mesh is not None  # eligible
    cfg = config.align
    device = ctx.device
    proxy = ObjectResult(name, own.label, asset=asset)  # each view's target, sized for the chosen asset
    targets = [
        target_in_frame(
            Targets(r.state, cfg.resolution, cfg.samples, config.seed, library=ctx.library, device=device)(proxy),
            r.pose,
        )
        for r in eligible
    ]
    hypotheses = [r.pose @ r.state.objects[name].T for r in seen if r.state.objects[name].T is not None]
    if not hypotheses:
        raise Pano3DError(
            "no view placed it (" + "; ".join(f"{r.view.name}: {r.state.objects[name].error}" for r in seen) + ")"
        )
    extents = local_extents(asset.mesh)
    samples = soft_samples(asset.mesh, cfg.samples, seed=config.seed, device=device)
    weights = weights_for(targets[0])
    T0 = np.stack([bound_transform(T, extents, targets[0].size_bounds) for T in hypotheses])
    with torch.no_grad():
        pose = SoftPose.around(T0, requires_grad=False, device=device)
        terms = evaluate_views(samples, extents, pose, targets, weights)
    order = torch.argsort(terms.total)[: cfg.keep].tolist()
    steps = Steps(iterations=cfg.iterations, bound_size=True)
    T_fit, fitted = fit(samples, extents, T0[order], targets, weights, steps, upright=cfg.upright)
    b = int(torch.argmin(fitted.total))
    obj = ObjectResult(name, own.label, asset=asset)
    obj.history = [StageStep(s.stage, best.pose @ s.T, dict(s.score)) for s in own.history]
    scores = fitted.row(b) | {"views": float(len(targets)), "hypotheses": float(len(hypotheses))}
    obj.place("fuse", T_fit[b], **scores)
    obj.mask_iou = scores["mask_iou"]
    return obj


def _polygon_in(layout: Layout | None, pose: np.ndarray):
    from shapely.geometry import Polygon

    if layout is None or layout.polygon is None or len(layout.polygon) < 3:
        return None
    xy = np.asarray(layout.polygon, dtype=np.float64) @ pose[:2, :2].T + pose[:2, 3]
    poly = Polygon(xy).buffer(0)
    return poly if not poly.is_empty else None


def merge_backgrounds(runs: list[ViewRun], config: PipelineConfig) -> tuple[Background, list[str]]:
    """The one room of the views (module docstring, 4) and any warnings."""
    from shapely.geometry import Polygon
    from shapely.geometry.polygon import orient
    from shapely.ops import unary_union

    from pipeline.background.room_mesh import room_mesh
    from pipeline.export.scene_export import merge_gaussians
    from pipeline.geometry.gaussians import transform_gaussians

    warnings: list[str] = []
    ref = runs[0].state.background
    layout = ref.layout
    polys = [p for r in runs if (p := _polygon_in(r.state.background.layout, r.pose)) is not None]
    if layout is not None and len(polys) > 1:
        union = unary_union(polys)
        if isinstance(union, Polygon):
            shape = orient(union.simplify(0.01), sign=1.0)
            sources = "+".join(
                dict.fromkeys(r.state.background.layout.source for r in runs if r.state.background.layout)
            )
            layout = replace(layout, polygon=np.asarray(shape.exterior.coords)[:-1], source=f"merged:{sources}")
        else:
            warnings.append(
                "the views' floor polygons do not overlap (check the poses): the room is the reference view's"
            )
    centres = np.stack([r.pose[:3, 3] for r in runs])
    parts = []
    for k, r in enumerate(runs):
        g = r.state.background.gaussians
        if g is None or len(g) == 0:
            continue
        g = transform_gaussians(g, r.pose)
        d = np.linalg.norm(np.asarray(g.means)[:, None, :] - centres[None], axis=-1)
        keep = np.flatnonzero(d.argmin(axis=1) == k)
        parts.append(
            replace(
                g,
                **{
                    f: getattr(g, f)[keep]
                    for f in ("means", "log_scales", "quats", "opacity_logits", "sh_dc", "sh_rest")
                },
            )
        )
    gaussians = merge_gaussians(parts) if parts else None
    mesh = ref.mesh
    if mesh is not None and layout is not ref.layout and layout is not None and ref.inpainted is not None:
        mesh = room_mesh(layout, ref.inpainted)
    return Background(inpainted=ref.inpainted, layout=layout, gaussians=gaussians, mesh=mesh), warnings


def views_entry(
    runs: list[ViewRun],
    reports: dict[str, dict],
    objects: dict[str, ObjectResult],
    owners: dict[str, int],
    scale: ScaleEvidence | None = None,
) -> dict:
    """transforms.json's `views`: the reference, where the poses came from, each view's
    c2w (reference frame), camera height and registration report, per object the
    views that saw it and the one its asset came from (`owners`: the index of the view
    that generated it), and where the scale came from (`scale`: the object sizes'
    correction, when nothing metric was given; else the heights or poses.json)."""
    by_object: dict[str, dict] = {}
    for name, obj in objects.items():
        seen = [r.view.name for r in runs if name in r.state.objects]
        src = runs[owners[name]].view.name if obj.asset is not None and name in owners else None
        by_object[name] = {"views": seen, "asset_view": src}
    return {
        "reference": runs[0].view.name,
        "poses": "registered" if reports else "poses.json",
        "views": [
            {
                "name": r.view.name,
                "panorama": r.view.panorama.name,
                "c2w": [[float(v) for v in row] for row in r.pose],
                "camera_height": float(r.state.camera_height),
                "registration": reports.get(r.view.name),
            }
            for r in runs
        ],
        "objects": by_object,
        "scale": scale.as_dict()
        if scale is not None
        else {"source": "poses.json" if not reports else "camera heights"},
    }


def scaled_run(run: ViewRun, f: float) -> ViewRun:
    """The view's run with every length multiplied by f: its position in the reference
    frame, its camera height, and its background and placements about its own camera."""
    pose = np.array(run.pose, dtype=np.float64)
    pose[:3, 3] *= f
    state = replace(
        run.state,
        camera_height=run.state.camera_height * f,
        background=scaled_background(run.state.background, f),
        objects={name: scaled_object(o, f) for name, o in run.state.objects.items()},
    )
    return replace(run, pose=pose, state=state)


def seen_from(objects: list[ObjectResult], world_to_view: np.ndarray, camera_height: float) -> SceneResult:
    """The objects (no room) moved into a view's camera frame by `world_to_view` (4, 4),
    as a scene that `export.previews.SceneCaster` renders from that view's camera."""
    moved = [replace(o, T=None if o.T is None else world_to_view @ o.T) for o in objects]
    return SceneResult(objects=moved, background=Background(), camera_height=camera_height)


def view_previews(result: SceneResult, runs: list[ViewRun], out: Path) -> dict[str, str]:
    """preview/views/<view>/overlay.png and render_panorama.png of every further view:
    the fused objects seen from that view's camera (objects only, no room)."""
    from pipeline.export.previews import SceneCaster, overlay_image
    from pipeline.export.scene_export import _save_png

    written = {}
    for r in runs[1:]:
        seen = seen_from(result.objects, np.linalg.inv(r.pose), r.state.camera_height)
        caster = SceneCaster.of(seen)
        instances, shaded = caster.views(r.state.inputs.panorama.height)
        assert shaded is not None
        folder = out / "preview" / "views" / r.view.name
        for name, image in (
            ("overlay.png", overlay_image(seen, r.state.inputs, instances)),
            ("render_panorama.png", shaded),
        ):
            path = _save_png(image, folder / name)
            written[path.relative_to(out).as_posix()] = str(path)
    return written


def compose_views(
    source: str | Path | MultiViewFolder,
    config: PipelineConfig,
    workdir: str | Path,
    out_dir: str | Path | None = None,
    progress: ProgressCallback | None = None,
    cancel: Callable[[], bool] | None = None,
    assets: dict[str, str] | None = None,
    until: str | None = None,
) -> tuple[SceneResult, list[ViewRun]]:
    """The fused scene of a multi-view folder (module docstring) and each view's run.
    until="physics": stop before compose and export (the benchmark scores the objects).
    assets: user meshes by instance name (the `upload` generator), given to every view."""
    from pipeline import registry
    from pipeline.runner import Cancelled, Pipeline

    folder = source if isinstance(source, MultiViewFolder) else scan_views(source)
    if len(folder.views) < 2:
        raise Pano3DError(f"{folder.root} has one panorama: compose it as a single view")
    workdir = Path(workdir)
    out = Path(out_dir) if out_dir is not None else workdir / "out"
    pipeline = Pipeline(config)
    pipeline.check_backends()
    n = len(folder.views)
    t_start = time.perf_counter()

    done = [0.0] * n

    def relay(k: int) -> ProgressCallback:
        # Each view's runs are one share of the bar (each view runs in three passes, so
        # the bar is the sum of the views' progress), the fused steps the last share.
        def emit(e: ProgressEvent) -> None:
            done[k] = max(done[k], e.fraction)
            if progress is not None:
                progress(replace(e, fraction=sum(done) / (n + 1), message=f"{folder.names[k]}: {e.message}"))

        return emit

    boxes = read_view_boxes(folder)
    gt_file = folder.root / "gt.json"
    gt = json.loads(gt_file.read_text()) if gt_file.is_file() else None  # scan_views has checked it
    poses, reports = load_poses(folder, config)
    inputs = {v.name: view_inputs(v, boxes.get(v.name), config, workdir / "boxes" / v.name, gt) for v in folder.views}
    found = {}
    for view in folder.views:
        if not (config.camera_height or view.camera_height):  # the view's depth stage measures it
            state, _ = pipeline.run_stages(
                inputs[view.name], workdir / f"{view.name}-height", None, out, cancel, until="depth"
            )
            found[view.name] = float(state.camera_height)
    heights, poses = shared_heights(folder, poses, bool(reports), found, config)
    for view in folder.views:
        inputs[view.name].camera_height = heights[view.name]
        inputs[view.name].assets.update(assets or {})

    def run(k: int, until: str) -> PipelineState:
        view = folder.views[k]
        return pipeline.run_stages(inputs[view.name], workdir / view.name, relay(k), out, cancel, until=until)[0]

    # Each instance's asset is generated once, in its asset view, and given to the others
    # before their align stage (module docstring, 2).
    states = [run(k, "crops") for k in range(n)]
    ranked = asset_views(states)
    while True:
        owners = {name: views[0] for name, views in ranked.items() if views}
        for k, view in enumerate(folder.views):
            inputs[view.name].generate_only = frozenset(name for name, o in owners.items() if o == k)
            states[k] = run(k, "generate")
        failed = [name for name, o in owners.items() if not _has_mesh(states[o], name)]
        if not failed:
            break
        for name in failed:  # the next view by solid angle generates it, as if this one had no crop
            ranked[name] = ranked[name][1:]
    runs: list[ViewRun] = []
    for k, view in enumerate(folder.views):
        inputs[view.name].given_assets = {
            name: [
                asset_for_view(
                    a, states[o].crops[name], poses[folder.names[o]], states[k].crops[name], poses[view.name]
                )
                for a in _candidates(states[o], name)
            ]
            for name, o in owners.items()
            if o != k and name in states[k].crops
        }
        runs.append(ViewRun(view, poses[view.name], inputs[view.name], run(k, PER_VIEW_UNTIL)))

    def emit(stage: str, status, fraction: float, message: str = "", index=None, total=None) -> None:
        if progress is not None:
            progress(
                ProgressEvent(
                    stage,
                    status,
                    (n + fraction) / (n + 1),
                    message,
                    index,
                    total,
                    round(time.perf_counter() - t_start, 3),
                )
            )

    def check_cancel() -> None:
        if cancel is not None and cancel():
            raise Cancelled("the run was cancelled")

    def context(stage: str, lo: float, hi: float) -> StageContext:
        return StageContext(
            stage,
            config,
            workdir,
            out,
            lambda f, m="", i=None, t=None: emit(stage, "progress", lo + (hi - lo) * f, m, i, t),
            check_cancel,
        )

    t_fused = time.perf_counter()
    emit("fuse", "started", 0.0, f"{n} views")
    objects = fuse_objects(runs, owners, config, context("fuse", 0.0, 0.5))
    scale = None
    if reports and len(found) == n and all(r.state.depth_source == "floor-prior" for r in runs):
        # Nothing metric was given: the objects' sizes correct the heights' scale (module docstring, 3).
        scale = object_scale(list(objects.values()), heights_sigma([r.state.background.layout for r in runs]))
        runs = [scaled_run(r, scale.factor) for r in runs]
        objects = {name: scaled_object(o, scale.factor) for name, o in objects.items()}
    background, warnings = merge_backgrounds(runs, config)
    ref = runs[0].state
    ref_inputs = replace(
        ref.inputs,
        warnings=[w for r in runs for w in r.state.inputs.warnings] + warnings,
        # an instance dropped in one view but fused from another is not skipped
        skipped=[
            (f"{r.view.name}/{name}", why) for r in runs for name, why in r.state.inputs.skipped if name not in objects
        ],
    )
    state = replace(ref, inputs=ref_inputs, objects=objects, background=background, result=None, outputs={})
    stages = ("physics",) if until == "physics" else ("physics", "compose", "export")
    for k, stage in enumerate(stages):
        ctx = context(stage, 0.5 + 0.5 * k / len(stages), 0.5 + 0.5 * (k + 1) / len(stages))
        delta = registry.get(stage, pipeline.backend_name(stage)).load()(state, ctx) or {}
        for key, value in delta.items():
            setattr(state, key, value)
        if stage == "compose" and state.result is not None:
            state.result.views = views_entry(runs, reports, objects, owners, scale)  # before export writes it
    if until == "physics":
        return SceneResult(list(state.objects.values()), background, state.camera_height), runs
    result = state.result
    if result is None:
        raise Pano3DError("the compose stage produced no result")
    result.seconds = {"fuse": round(time.perf_counter() - t_fused, 4)}
    result.outputs = dict(state.outputs)
    if config.export.previews:
        result.outputs |= view_previews(result, runs, out)
    emit("fuse", "finished", 1.0, f"{len(result.placed)} / {len(result.objects)} objects")
    return result, runs
