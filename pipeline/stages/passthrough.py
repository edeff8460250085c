"""`none` backends: stages that leave the scene as it is (refine, physics, background)."""

from __future__ import annotations

from pipeline.stages.base import PipelineState, StageContext, StageOutput


def none(state: PipelineState, ctx: StageContext) -> StageOutput:
    return {}
