"""Depth stage: where the metric depth of the panorama comes from.

`given`: the input's depth file (ray length, conventions section 2); an error without
one. Without a given camera height it is measured from that depth's floor. `gt`: a
synthetic scene's ground-truth depth (benchmarks only). `none`: no depth.
`floor-prior`: no depth map, but per-object constraints and pseudo point clouds from
the masks, the camera height and the floor (pipeline.priors.floor), in
`state.constraints` (name -> ObjectPrior) and, readable, in workdir/depth/floor_prior.json.
`auto` (default): `given` when the input has depth, else `floor-prior`.
"""

from __future__ import annotations

import json
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from pipeline.errors import DEPTH_INPUT, Pano3DError
from pipeline.scene import Background
from pipeline.stages.base import PipelineState, StageContext, StageOutput

if TYPE_CHECKING:
    from pipeline.background.robust import RoomLayout
    from pipeline.priors.floor import ObjectPrior

#: Latitude below which a level panorama sees mostly floor (the nadir region).
NADIR_LAT_DEG = -50.0


def camera_height_of(state: PipelineState, ctx: StageContext, depth: np.ndarray) -> float | None:
    """The camera height: the config's or the input's, else measured from the depth map's
    floor around the nadir (pixels of no instance below NADIR_LAT_DEG), so that the
    stages before the background's layout (crops, generate, physics) stand objects on
    the floor of this depth and not of the 1.6 m default. None when neither works."""
    known = ctx.config.camera_height or state.inputs.camera_height
    if known:
        return float(known)
    from pipeline.background.layout import camera_height_from_depth, mask_union

    occupied = mask_union([i.mask for i in state.inputs.instances if i.mask is not None], depth.shape)
    height = camera_height_from_depth(depth, np.full(1, np.radians(NADIR_LAT_DEG)), occupied)
    return height if height is not None and 0.3 < height < 5.0 else None


def given(state: PipelineState, ctx: StageContext) -> StageOutput:
    depth = state.inputs.panorama.depth
    if depth is None:
        raise Pano3DError(
            f"depth.backend=given needs a depth input; give {DEPTH_INPUT} (16-bit PNG in mm, "
            ".npy or .exr in metres) or use depth.backend=auto"
        )
    out: StageOutput = {"depth": depth, "depth_source": "given"}
    height = camera_height_of(state, ctx, depth)
    if height is not None:
        out["camera_height"] = height
    return out


def none(state: PipelineState, ctx: StageContext) -> StageOutput:
    return {"depth": None, "depth_source": "none"}


def gt(state: PipelineState, ctx: StageContext) -> StageOutput:
    if not state.inputs.gt:
        raise Pano3DError(
            "depth.backend=gt reads a synthetic scene's ground-truth depth and is for benchmarks; "
            "this input is not a synthetic scene folder (no gt.json) - use depth.backend=auto"
        )
    if state.inputs.panorama.depth is None:
        raise Pano3DError(
            "depth.backend=gt: the synthetic scene folder has no depth/ file; regenerate it with pano3d synth"
        )
    return {"depth": state.inputs.panorama.depth, "depth_source": "gt"}


def _layout(
    state: PipelineState, ctx: StageContext, camera_height: float | None, contacts: np.ndarray | None = None
) -> RoomLayout:
    """The background's checked room layout (`pipeline.background.room_layout`: an
    estimate or a fallback, never absurd; HorizonNet's first with background.layout=horizon,
    `robust.horizon_room_layout`), for depth.layout on."""
    from pipeline.background.robust import layout_finder

    cfg = ctx.config.background
    masks = [i.mask for i in state.inputs.instances if i.mask is not None]
    if state.inputs.panorama.void is not None:
        masks.append(state.inputs.panorama.void)  # pole caps: no evidence
    return layout_finder(cfg.layout, ctx.device)(
        state.inputs.panorama.rgb,
        masks,
        camera_height,
        manhattan=cfg.manhattan,
        working_height=cfg.working_height,
        contacts=contacts,
        default_camera_height=ctx.config.default_camera_height,
        doorway=cfg.doorway,
    )


#: background.layout values whose room is the estimated one, which the floor prior hands on.
ROOM_LAYOUTS = ("estimate", "horizon")


def _floor_contacts(constraints: dict[str, ObjectPrior]) -> np.ndarray:
    """(K, 2) world x-y floor contacts of the objects standing on the floor."""
    xy = [p.contacts[:, :2] for p in constraints.values() if p.kind == "floor" and len(p.contacts)]
    return np.concatenate(xy) if xy else np.zeros((0, 2))


def _no_layout(ctx: StageContext) -> str:
    if not ctx.config.depth.layout:
        return "none: depth.layout is off"
    return f"none: background.layout={ctx.config.background.layout} builds the room"


def floor_prior(state: PipelineState, ctx: StageContext) -> StageOutput:
    """The floor prior's constraints, the camera height and the room layout: one camera
    height for all of them. The layout is checked against the objects' floor contacts
    found at that height; when it fails, the room falls back (a rectangle, then a box)
    at the same height and a warning says so."""
    from pipeline.background.robust import check_layout
    from pipeline.priors.floor import floor_prior as prior
    from pipeline.priors.sizes import placement_of, typical_size

    known = ctx.config.camera_height or state.inputs.camera_height
    # the prior works without a layout
    found = _layout(state, ctx, known) if ctx.config.depth.layout else None
    height = state.camera_height
    if found is not None and not known:
        height = float(found.layout.camera_height)
    lib = ctx.library
    masks: dict[str, np.ndarray] = {}
    placements: dict[str, str | None] = {}
    sizes: dict[str, np.ndarray | None] = {}
    for inst in state.inputs.instances:
        if inst.mask is None or inst.name not in state.objects or state.objects[inst.name].status == "failed":
            continue
        ids = lib.find(inst.label)
        entry = lib.entry(ids[0]) if ids else None
        masks[inst.name] = np.asarray(inst.mask, bool)
        # Labels the library lacks take the size table's row (pipeline.priors.sizes).
        placements[inst.name] = entry.placement if entry else placement_of(inst.label)
        sizes[inst.name] = np.asarray(entry.size, dtype=np.float64) if entry else typical_size(inst.label)
    constraints = prior(masks, height, placements, sizes)
    if found is not None and ctx.config.background.layout not in ROOM_LAYOUTS:
        # background.layout=box or given: the user overrides the estimated room, so only
        # its camera height is kept; the background stage builds the room at that height.
        found = None
    if found is not None:
        contacts = _floor_contacts(constraints)
        if check_layout(found.layout, contacts) is not None:
            found = _layout(state, ctx, height, contacts)
        if found.layout.source != "box":
            # A box has no wall evidence: it must not bound the hidden objects' distances.
            constraints = prior(masks, height, placements, sizes, found.layout.polygon)
    layout = found.layout if found is not None else None
    record = {
        name: {
            "kind": p.kind,
            "distance": p.distance,
            "bottom_z": p.bottom_z,
            "support": p.support,
            "contacts": len(p.contacts),
            "points": len(p.points),
            "reason": p.reason,
        }
        for name, p in constraints.items()
    }
    folder = ctx.workdir / "depth"
    folder.mkdir(parents=True, exist_ok=True)
    summary = {
        "camera_height": height,
        "layout": layout.source if layout is not None else _no_layout(ctx),
        "objects": record,
    }
    (folder / "floor_prior.json").write_text(json.dumps(summary, indent=1))
    out: StageOutput = {
        "depth": None,
        "depth_source": "floor-prior",
        "constraints": constraints,
        "camera_height": height,
    }
    if found is not None:
        # The layout is the background's; physics reads it from there to keep objects in the room.
        out["background"] = Background(layout=found.layout)
        if found.warnings:
            out["inputs"] = replace(state.inputs, warnings=list(state.inputs.warnings) + found.warnings)
    return out


def auto(state: PipelineState, ctx: StageContext) -> StageOutput:
    if state.inputs.panorama.depth is not None:
        return given(state, ctx)
    return floor_prior(state, ctx)
