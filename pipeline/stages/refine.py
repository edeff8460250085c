"""Refine stage backend `render-compare-step`: coarse-to-fine refinement (C2F, paper
section 4) of every placed object with the CPU refiner (pipeline.align.refine).

Every step is recorded in the object's history (stage "refine"): k, the Chamfer to
the pseudo point cloud before and at the candidate, and whether it was accepted; a
rejected step records the kept T. Objects without a point cloud to monitor (no
depth, no prior) are left as they are.
"""

from __future__ import annotations

from pipeline.align.hypotheses import local_extents
from pipeline.align.refine import RenderCompareStep, coarse_to_fine
from pipeline.align.render_compare import weights_for
from pipeline.geometry.surface import sample_surface
from pipeline.render.soft import soft_samples
from pipeline.scene import ObjectResult
from pipeline.stages.align import Targets
from pipeline.stages.base import PipelineState, StageContext, StageOutput, run_per_object

#: Surface points of the Chamfer that decides acceptance.
CHAMFER_SAMPLES = 4000


def render_compare_step(state: PipelineState, ctx: StageContext) -> StageOutput:
    cfg = ctx.config.refine
    seed = ctx.config.seed
    targets = Targets(state, cfg.resolution, ctx.config.align.samples, seed, library=ctx.library, device=ctx.device)

    def one(obj: ObjectResult) -> None:
        if obj.T is None:
            return
        target = targets(obj)
        mesh = obj.asset_mesh()
        refiner = RenderCompareStep(
            soft_samples(mesh, ctx.config.align.samples, seed=seed, device=ctx.device),
            local_extents(mesh),
            weights_for(target),
            cfg.iterations,
            ctx.config.align.upright,
        )
        surface = sample_surface(mesh, CHAMFER_SAMPLES, seed=seed).points
        _, steps = coarse_to_fine(obj.T, target, refiner.samples, surface, refiner, cfg.max_steps, cfg.tau)
        kept = obj.T
        for s in steps:
            kept = s.T if s.accepted else kept
            obj.place(
                "refine", kept, step=s.k, chamfer_before=s.chamfer_before, chamfer=s.chamfer, accepted=float(s.accepted)
            )

    run_per_object(ctx, state, one, parallel=True)
    return {"objects": state.objects}
