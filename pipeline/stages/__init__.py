"""Pipeline stages. Each backend is a function `(state, ctx) -> StageOutput` returning the
fields of `PipelineState` it produced; the runner checkpoints exactly that dict. The
types and the per-object helper are in `pipeline.stages.base`."""
