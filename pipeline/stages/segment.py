"""Segment stage: box prompts -> instance masks (instances that already have a mask
pass through untouched).

Interface: `segment(panorama, instances, config) -> instances`, the backend chosen by
`config.backend`: the CPU backend `grabcut` (`pipeline.segment.grabcut`); the learned
`grounded-sam` (models/perception) passes its own segmenter to `run`.

`run(state, ctx)` is the stage function: it segments object by object, so one
box that cannot be segmented fails that object only.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from pipeline.config import SegmentConfig
from pipeline.errors import Pano3DError
from pipeline.scene import Instance, ObjectResult, Panorama
from pipeline.segment.grabcut import grabcut
from pipeline.stages.base import PipelineState, StageContext, StageOutput, run_per_object


def segment(panorama: Panorama, instances: list[Instance], config: SegmentConfig) -> list[Instance]:
    """Instances with masks, by the CPU backend `grabcut`: box prompts (mask None, box
    set) get an (H, 2H) bool mask; the others are returned as they are. The input list and
    instances are not modified. (The registry chooses the backend; a learned one passes
    its own segmenter to `run`.)"""
    if all(inst.mask is not None or inst.box is None for inst in instances):
        return list(instances)
    return grabcut(panorama, instances, config)


def run(
    state: PipelineState,
    ctx: StageContext,
    segmenter: Callable[[Panorama, list[Instance], SegmentConfig], list[Instance]] = segment,
) -> StageOutput:
    """Stage function: segment each box-prompt object with `segmenter` (default: GrabCut,
    `segment`; a learned backend passes its own); one
    that yields fewer than inputs.min_mask_pixels pixels (or cannot be cropped) fails alone."""
    by_name = {inst.name: inst for inst in state.inputs.instances}
    if all(inst.mask is not None or inst.box is None for inst in by_name.values()):
        return {}
    min_pixels = ctx.config.inputs.min_mask_pixels

    def one(obj: ObjectResult) -> None:
        inst = by_name[obj.name]
        if inst.mask is not None or inst.box is None:
            return
        done = segmenter(state.inputs.panorama, [inst], ctx.config.segment)[0]
        n = int(np.count_nonzero(done.mask)) if done.mask is not None else 0
        if n < min_pixels:
            raise Pano3DError(
                f"{ctx.config.segment.backend} found {n} object pixel(s) in the box, fewer than "
                f"inputs.min_mask_pixels = {min_pixels}; draw a tighter box or give a mask"
            )
        by_name[obj.name] = done

    run_per_object(ctx, state, one)
    inputs = dataclasses.replace(state.inputs, instances=list(by_name.values()))
    return {"inputs": inputs, "objects": state.objects}
