"""Generate backends for benchmarks only; both read the synthetic scene's gt.json.

`library-loo`: the `library` generator (same ranking, same depth-lift fallback) with
each instance's ground-truth asset left out of its pool - the realistic setting in
which the generated shape differs from the true one, as the paper's TRELLIS outputs do.

`oracle`:

A fixed, reproducible stand-in for an image-to-3D generator, so that alignment can be
measured apart from generation (issue 7, the alignment benchmark): each instance gets
its ground-truth asset, with a generator's typical errors put back in:

- an anisotropic rescale of 0.8-1.25 per local axis (shape error);
- a random quarter turn about +Z (the generator does not know the object's front).

then re-normalised to the asset local frame (centred, largest side 1). The turn is a
multiple of 90 deg on purpose: a generator returns an axis-aligned object, and a
turn in between would rotate the object inside its own bounding box, which caps the
box IoU of every aligner (IoU-B takes the box axes from T).

Both errors are drawn from a generator seeded by (config seed, instance name), so a
run is reproducible and independent of the instance order.
"""

from __future__ import annotations

import math
import zlib
from typing import Any

import numpy as np
import trimesh

from pipeline.assets import AssetLibrary
from pipeline.assets.frame import normalize_to_local_frame
from pipeline.errors import Pano3DError
from pipeline.geometry.transforms import yaw_matrix
from pipeline.scene import Asset, ObjectResult
from pipeline.stages.base import PipelineState, StageContext, StageOutput, run_per_object

STRETCH_RANGE = (0.8, 1.25)


def distort(mesh: trimesh.Trimesh, rng: np.random.Generator) -> tuple[trimesh.Trimesh, dict[str, Any]]:
    """The local-frame mesh stretched per axis, turned by a quarter turn and
    re-normalised; returns it and what was drawn ({"stretch": (3,), "turn_deg": k*90})."""
    stretch = rng.uniform(*STRETCH_RANGE, size=3)
    turn = int(rng.integers(4)) * 90
    A = np.eye(4)
    A[:3, :3] = yaw_matrix(math.radians(turn)) @ np.diag(stretch)
    out = mesh.copy()
    out.apply_transform(A)
    # the file axes are already the local axes: up +Z, front -Y
    return normalize_to_local_frame(out, up="+z", front="-y"), {"stretch": stretch.tolist(), "turn_deg": turn}


def gt_assets(state: PipelineState, backend: str, purpose: str, instead: str) -> dict[str, str]:
    """Instance name -> ground-truth asset id from the scene's gt.json; a clear error
    for an input that is not a synthetic scene folder."""
    gt = state.inputs.gt
    if not gt or "instances" not in gt:
        raise Pano3DError(
            f"generate.backend={backend} {purpose} of a synthetic scene folder (gt.json); it is for "
            f"benchmarks - {instead}"
        )
    return {i["name"]: i["asset"] for i in gt["instances"]}


def _asset_of(assets: dict[str, str], name: str) -> str:
    if name not in assets:
        raise Pano3DError(
            f"gt.json has no instance {name!r}; a benchmark generator only knows the scene's own instances"
        )
    return assets[name]


def oracle(state: PipelineState, ctx: StageContext) -> StageOutput:
    from pipeline.stages.generate import generates

    assets = gt_assets(state, "oracle", "reads the ground-truth assets", "use another generator for real panoramas")
    lib = AssetLibrary.default()

    def one(obj: ObjectResult) -> None:
        if not generates(state, obj):
            return
        asset_id = _asset_of(assets, obj.name)
        rng = np.random.default_rng([ctx.config.seed, zlib.crc32(obj.name.encode())])
        mesh, drawn = distort(lib.load(asset_id), rng)
        obj.asset = Asset(source=f"oracle:{asset_id}", mesh=mesh, score=1.0, hints={"oracle": drawn})

    run_per_object(ctx, state, one)
    return {"objects": state.objects}


def library_loo(state: PipelineState, ctx: StageContext) -> StageOutput:
    from pipeline.stages.generate import run_library

    assets = gt_assets(
        state, "library-loo", "leaves out the ground-truth asset of each instance", "use generate.backend=library"
    )
    return run_library(state, ctx, lambda name: (_asset_of(assets, name),))
