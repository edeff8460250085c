"""Background stage, `classical` backend (CPU, no learned weights): the empty room.

1. Layout (`background.layout`): a layout already in the state is reused (an earlier
   stage, such as the depth stage's floor prior or an aligner, may compute one with
   `pipeline.background.estimate_layout` and hand it on as
   `{"background": Background(layout=...)}`); otherwise `estimate` (from the image),
   `given` (from a measured depth map), `box` or `horizon` (HorizonNet). `estimate` is
   checked and falls back (`pipeline.background.robust.room_layout`: a rectangle from the
   floor boundary, then a box around the camera and the placed objects), saying so in a
   warning and in `layout.source`; `horizon` is checked the same way and, when its room
   is rejected, falls back to that whole chain, saying so as well
   (`robust.horizon_room_layout`).
2. Inpainting (`background.inpaint`): the objects' masks, dilated, are filled.
3. Background Gaussians from the inpainted panorama placed on the layout, or on the
   depth map with `given` (objects' pixels take the layout's depth).
4. The room mesh (`background.room_mesh`), textured with the inpainted panorama.

One camera height for objects, room and physics: once objects are placed, the room
keeps the height they stand at (`fixed_camera_height`); before that (no objects) it is
the layout's when none was given (config or input), so transforms.json and the layout agree.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from pipeline.background.inpaint import inpaint
from pipeline.background.layout import box_layout, layout_from_depth, occlusion_mask
from pipeline.background.robust import layout_finder
from pipeline.background.room_mesh import room_mesh
from pipeline.background.splats import background_gaussians
from pipeline.background.surfaces import layout_depth
from pipeline.errors import DEPTH_INPUT, Pano3DError
from pipeline.geometry.boxes import oriented_box_of_mesh
from pipeline.scene import Background, Layout
from pipeline.stages.base import PipelineState, StageContext, StageOutput

#: Depth sources that measure the room (the input's depth file, a synthetic scene's
#: ground truth). Only these fix the scale or carry a `given` layout: an estimated
#: depth would bring back the camera height it assumed.
MEASURED_DEPTH = ("given", "gt")


def _footprints(state: PipelineState) -> list[np.ndarray]:
    """World x-y footprint corners of the placed objects (for the box fallback)."""
    out = []
    for obj in state.objects.values():
        if obj.status == "placed" and obj.T is not None and obj.asset is not None and obj.asset.mesh is not None:
            box = oriented_box_of_mesh(obj.asset_mesh(), obj.world_T())
            out.append(np.asarray(box.footprint().exterior.coords))
    return out


def choose_layout(
    state: PipelineState, ctx: StageContext, masks: list[np.ndarray], camera_height: float | None
) -> tuple[Layout, list[str]]:
    """The layout this stage uses and any warnings (see the module docstring).
    camera_height: the one the objects stand at, when fixed; every layout keeps it."""
    if state.background.layout is not None:
        return state.background.layout, []
    cfg = ctx.config.background
    depth = state.depth if state.depth_source in MEASURED_DEPTH else None
    if cfg.layout == "given":
        if depth is None:
            raise Pano3DError(
                f"background.layout=given needs a depth map; give {DEPTH_INPUT} or use background.layout=estimate"
            )
        return layout_from_depth(depth, masks, manhattan=cfg.manhattan, working_height=cfg.working_height), []
    footprints = _footprints(state)
    if cfg.layout == "box":
        return box_layout(footprints, camera_height or ctx.config.default_camera_height), []
    # Footprints of placed objects stand on (or above) the floor: the room must hold them.
    contacts = np.concatenate(footprints) if footprints else None
    found = layout_finder(cfg.layout, ctx.device)(
        state.inputs.panorama.rgb,
        masks,
        camera_height,
        depth=depth,
        manhattan=cfg.manhattan,
        working_height=cfg.working_height,
        contacts=contacts,
        footprints=footprints,
        default_camera_height=ctx.config.default_camera_height,
        doorway=cfg.doorway,
    )
    return found.layout, found.warnings


def fixed_camera_height(state: PipelineState, ctx: StageContext) -> float | None:
    """The camera height the room must use: the config's or the input's, else the one
    the objects were placed at (the depth stage's, in `state.camera_height`) once any
    object is placed, so objects, room and physics share one number; None when nothing
    fixes it yet (the layout then measures it)."""
    given = ctx.config.camera_height or state.inputs.camera_height
    if given:
        return float(given)
    if any(o.status == "placed" and o.T is not None for o in state.objects.values()):
        return float(state.camera_height)
    return None


def classical(state: PipelineState, ctx: StageContext) -> StageOutput:
    """The `classical` background (module docstring): a `background` field, plus the
    camera height when none was given and the inputs when there are warnings."""
    cfg = ctx.config.background
    pano = state.inputs.panorama
    masks = [np.asarray(i.mask, bool) for i in state.inputs.instances if i.mask is not None]
    given_height = fixed_camera_height(state, ctx)
    ctx.report(0.0, "room layout")
    # Pixels without image data (pole caps) carry no wall evidence either.
    void = [pano.void] if pano.void is not None else []
    layout, warnings = choose_layout(state, ctx, masks + void, given_height)
    ctx.check_cancel()
    ctx.report(0.3, "inpainting")
    hole = occlusion_mask(masks, pano.rgb.shape[:2], cfg.mask_dilation)
    _, surfaces = layout_depth(layout, pano.height)
    inpainted = inpaint(
        pano.rgb,
        hole,
        surfaces,
        backend=cfg.inpaint,
        height=cfg.working_height,
        method=cfg.inpaint_method,
        device=ctx.config.device,
    )
    ctx.check_cancel()
    ctx.report(0.5, "background Gaussians")
    follow = state.depth if layout.source == "given" and state.depth_source in MEASURED_DEPTH else None
    gaussians = background_gaussians(
        inpainted,
        layout,
        height=min(cfg.gaussian_height, pano.height),
        depth=follow,
        hole=hole if follow is not None else None,
        merge_levels=cfg.merge_levels,
        merge_tolerance=cfg.merge_tolerance,
    )
    ctx.report(0.8, "room mesh")
    mesh = room_mesh(layout, inpainted) if cfg.room_mesh else None
    delta: StageOutput = {"background": Background(inpainted=inpainted, layout=layout, gaussians=gaussians, mesh=mesh)}
    if given_height is None:
        delta["camera_height"] = float(layout.camera_height)
    if warnings:
        # Warnings travel with the inputs, where the compose stage collects them.
        delta["inputs"] = replace(state.inputs, warnings=list(state.inputs.warnings) + warnings)
    return delta
