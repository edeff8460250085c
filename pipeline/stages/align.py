"""Align stage backends `render-compare` (default), `opt` (the paper's OPT baseline)
and `icp` (its ICP baseline); the algorithms live in `pipeline.align`.

`render-compare` and `opt` build one `AlignTarget` per instance from its crop, the
panorama, the other instances' masks, measured depth (depth sources `given` / `gt`) or
the depth prior's constraints (`floor-prior`); `icp` takes the crop depth's points or
the floor prior's. Each places the asset with the resulting T.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from pipeline.align.target import AlignTarget, build_target
from pipeline.assets import AssetLibrary
from pipeline.errors import DEPTH_INPUT, Pano3DError
from pipeline.geometry import backproject_pinhole
from pipeline.priors.floor import ObjectPrior
from pipeline.priors.sizes import size_range, typical_size
from pipeline.scene import CropView, ObjectResult
from pipeline.stages.base import PipelineState, StageContext, StageOutput, run_per_object

if TYPE_CHECKING:
    import torch

#: Depth sources that are measurements (not priors).
MEASURED_SOURCES = ("given", "gt")


def size_prior(obj: ObjectResult, lib: AssetLibrary) -> np.ndarray | None:
    """(3,) typical (w, d, h) metres: the generator's size hint, else the library entry of
    the label, else the label's row of the size table (`pipeline.priors.sizes`). A
    library asset of another kind than the label (a stand-in) brings its own kind's
    size: the label's typical size is used instead."""
    from pipeline.generators.base import HINT_SIZE

    hint = obj.asset.hints.get(HINT_SIZE) if obj.asset is not None else None
    if hint is not None and not stand_in(obj, lib):
        return np.asarray(hint, dtype=np.float64)
    ids = lib.find(obj.label)
    return np.asarray(lib.entry(ids[0]).size, dtype=np.float64) if ids else typical_size(obj.label)


def stand_in(obj: ObjectResult, lib: AssetLibrary) -> bool:
    """Whether the object's shape is an asset of `lib` of another kind than its label (the
    library's lookup of the label by name and synonym does not hold it)."""
    from pipeline.generators.base import HINT_ASSET_ID

    asset_id = obj.asset.hints.get(HINT_ASSET_ID) if obj.asset is not None else None
    return asset_id is not None and asset_id in lib.ids() and asset_id not in lib.find(obj.label)


class Targets:
    """Builds the AlignTarget of any instance of a state at one compare resolution, its
    tensors on `device`; the size priors of labels come from `library` (the stage context's)."""

    def __init__(
        self,
        state: PipelineState,
        resolution: int,
        samples: int,
        seed: int,
        *,
        library: AssetLibrary,
        device: torch.device | str = "cpu",
    ):
        self.state = state
        self.device = device
        self.library = library
        self.resolution = resolution
        self.samples = samples
        self.seed = seed
        self.masks = {i.name: np.asarray(i.mask, bool) for i in state.inputs.instances if i.mask is not None}
        self.union = np.logical_or.reduce(list(self.masks.values())) if self.masks else None
        self.depth = state.depth if state.depth_source in MEASURED_SOURCES else None

    def prior(self, name: str) -> ObjectPrior | None:
        p = self.state.constraints.get(name)
        return p if isinstance(p, ObjectPrior) else None

    def __call__(self, obj: ObjectResult) -> AlignTarget:
        crop = self.state.crops.get(obj.name)
        if crop is None or obj.asset is None or obj.asset.mesh is None:
            raise Pano3DError("no crop or asset to align (an earlier stage did not produce one)")
        own = self.masks[obj.name]
        others = self.union & ~own if self.union is not None else np.zeros_like(own)
        return build_target(
            obj.name,
            crop,
            self.state.inputs.panorama.rgb,
            own,
            others,
            self.depth,
            self.prior(obj.name),
            self.state.camera_height,
            size_prior(obj, self.library),
            self.resolution,
            self.seed,
            self.samples,
            size_range(obj.label),
            self.device,
        )


def hint_yaws(obj: ObjectResult, crop: CropView) -> list[float]:
    """World yaws (radians) the generator suggests (its yaw_deg hint), if any."""
    from pipeline.generators.base import HINT_YAW, object_yaw

    hint = obj.asset.hints.get(HINT_YAW) if obj.asset is not None else None
    return [] if hint is None else [object_yaw(crop, float(hint))]


def render_compare(state: PipelineState, ctx: StageContext) -> StageOutput:
    """With `align.init=a-vggt`, A-VGGT's prediction (through the registry's spec
    `pipeline.backends.AVGGT_PREDICT`) joins the hypotheses, with the boxes at its yaw and
    the opposite one (a front / back confusion is the likeliest error of a learned pose),
    and its translation and scale at every yaw (its own, the opposite, the hints' and the
    grid's, `hypotheses.turned`): the shipped model places and sizes objects usably but
    did not learn their heading (docs/avggt.md), so the yaw grid stays."""
    from pipeline import registry
    from pipeline.align.fit import Steps
    from pipeline.align.hypotheses import turned, uniform_yaws
    from pipeline.align.placement import per_object_top_k
    from pipeline.align.render_compare import RenderCompareSettings, align_render_compare
    from pipeline.backends import AVGGT_PREDICT
    from pipeline.generators.base import HINT_T
    from pipeline.geometry.transforms import yaw_of

    cfg = ctx.config.align
    targets = Targets(state, cfg.resolution, cfg.samples, ctx.config.seed, library=ctx.library, device=ctx.device)
    learned = cfg.init == "a-vggt"
    if learned:
        found = registry.get("align", "a-vggt").available()
        if not found.ok:
            raise Pano3DError(f"align.init=a-vggt needs the a-vggt backend: {found.reason}")
    predict = registry.import_attr(AVGGT_PREDICT) if learned else None
    settings = RenderCompareSettings(
        samples=cfg.samples,
        yaws=cfg.yaws,
        keep=cfg.keep,
        steps=Steps(iterations=cfg.iterations, bound_size=True),
    )

    def one(obj: ObjectResult) -> None:
        target = targets(obj)
        mesh = obj.asset_mesh()
        crop = state.crops[obj.name]
        yaws = hint_yaws(obj, crop)
        given = [obj.asset.hints[HINT_T]] if obj.asset is not None and HINT_T in obj.asset.hints else []
        if predict is not None:
            T_pred = predict(crop, mesh, cfg, str(ctx.device))
            yaw = yaw_of(T_pred[:3, :3] / np.linalg.norm(T_pred[:3, :3], axis=0))
            given += [T_pred, *turned(T_pred, [yaw + np.pi, *yaws, *uniform_yaws(cfg.yaws)])]
            yaws += [yaw, yaw + np.pi]
        T, scores = align_render_compare(mesh, target, yaws, given, cfg.upright, settings, ctx.config.seed)
        obj.mask_iou = scores["mask_iou"]
        obj.place("align", T, **scores)

    run_per_object(ctx, state, per_object_top_k(state, ctx, one), parallel=True)  # top_k candidates, best kept
    return {"objects": state.objects}


def opt(state: PipelineState, ctx: StageContext) -> StageOutput:
    from pipeline.align.opt import align_opt
    from pipeline.align.placement import per_object_top_k

    cfg = ctx.config.align
    targets = Targets(state, cfg.resolution, cfg.samples, ctx.config.seed, library=ctx.library, device=ctx.device)

    def one(obj: ObjectResult) -> None:
        target = targets(obj)
        T, scores = align_opt(obj.asset_mesh(), target, cfg.opt_iterations, cfg.upright, cfg.samples, ctx.config.seed)
        obj.mask_iou = scores["mask_iou"]
        obj.place("align", T, **scores)

    run_per_object(ctx, state, per_object_top_k(state, ctx, one), parallel=True)  # top_k candidates, best kept
    return {"objects": state.objects}


def icp(state: PipelineState, ctx: StageContext) -> StageOutput:
    from pipeline.align.icp import align_icp
    from pipeline.align.placement import per_object_top_k

    upright = ctx.config.align.upright

    def one(obj: ObjectResult) -> None:
        crop = state.crops.get(obj.name)
        if crop is None or obj.asset is None or obj.asset.mesh is None:
            raise Pano3DError("no crop or asset to align")
        prior = state.constraints.get(obj.name)
        if crop.depth is not None:
            pts = backproject_pinhole(crop.depth, crop.camera)[crop.mask]
            pts = pts[np.isfinite(pts).all(axis=1)]
        elif prior is not None and len(prior.points):
            pts = prior.points  # without depth: the floor prior's pseudo point cloud
        else:
            raise Pano3DError(
                f"the icp aligner needs depth or the floor prior's points: give {DEPTH_INPUT}, "
                "use depth.backend=floor-prior, or choose align.backend=render-compare"
            )
        T, scores = align_icp(obj.asset.mesh, pts, upright, ctx.config.seed)
        obj.place("align", T, **scores)

    run_per_object(ctx, state, per_object_top_k(state, ctx, one))  # generate.top_k candidates, best kept
    return {"objects": state.objects}
