"""Compose stage: gather placed objects and the background into the SceneResult."""

from __future__ import annotations

from pipeline.scene import SceneResult
from pipeline.stages.base import PipelineState, StageContext, StageOutput


def run(state: PipelineState, ctx: StageContext) -> StageOutput:
    objects = list(state.objects.values())
    warnings = list(state.inputs.warnings)
    warnings += [f"skipped instance {name}: {why}" for name, why in state.inputs.skipped]
    result = SceneResult(
        objects=objects,
        background=state.background,
        camera_height=state.camera_height,
        warnings=warnings,
        upright=state.inputs.upright,
    )
    return {"result": result}
