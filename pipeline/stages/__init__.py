"""Pipeline stages. Each backend is a function `(state, ctx) -> dict` returning the
fields of `PipelineState` it produced; the runner checkpoints exactly that dict."""
