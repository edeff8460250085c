"""Export stage: write the deliverables (GLB, PLY, transforms.json, previews)."""

from __future__ import annotations

from pipeline.errors import Pano3DError
from pipeline.forking import can_fork
from pipeline.stages.base import PipelineState, StageContext, StageOutput


def files(state: PipelineState, ctx: StageContext) -> StageOutput:
    from pipeline.export import export_scene

    if state.result is None or ctx.out_dir is None:
        raise Pano3DError("the export stage needs the compose stage's result and an output folder")
    # The export renders on the CPU whatever the device; a CUDA context in this process
    # is what rules out forking.
    processes = ctx.processes if can_fork(ctx.device.type) else 1
    outputs = export_scene(state.result, state.inputs, ctx.out_dir, ctx.config.export, processes)
    return {"outputs": outputs, "result": state.result}
