"""Export stage: write the deliverables (GLB, PLY, transforms.json, previews)."""

from __future__ import annotations


def files(state, ctx) -> dict:
    from pipeline.export import export_scene

    outputs = export_scene(state.result, state.inputs, ctx.out_dir, ctx.config.export)
    return {"outputs": outputs, "result": state.result}
