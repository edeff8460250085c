"""Physics stage backend `contact`: first decide what each object stands on
(pipeline.physics.support: floor, another object's top, or a wall for wall-mounted
labels, and a standing object that reaches through the wall it is seen against set
inside against it; recorded as `ObjectResult.support`, a correction as a "physics"
step with support 1; with measured depth only corrections within physics.max_move), then
(pipeline.physics.contact) set near-floor objects on the floor, separate interpenetrating
ones with minimal, order-independent, bounded moves, keep them inside the room polygon when a layout exists.

Every move is recorded in the moved object's history (stage "physics": the move
dx, dy, dz in metres, floor 1 when set on the floor, clamped 1 when bounded by
physics.max_move, overlapping 1 when it still interpenetrates another object).
"""

from __future__ import annotations

import numpy as np

from pipeline.geometry.boxes import OrientedBox, oriented_box_of_mesh
from pipeline.physics.contact import settle
from pipeline.physics.support import decide_supports
from pipeline.scene import ObjectResult
from pipeline.stages.align import MEASURED_SOURCES
from pipeline.stages.base import PipelineState, StageContext, StageOutput


def _box(obj: ObjectResult) -> OrientedBox:
    return oriented_box_of_mesh(obj.asset_mesh(), obj.world_T())


def contact(state: PipelineState, ctx: StageContext) -> StageOutput:
    placed = [o for o in state.objects.values() if o.status == "placed" and o.T is not None and o.asset is not None]
    if not placed:
        return {}
    layout = state.background.layout
    room = layout.polygon if layout is not None else None
    supports = decide_supports(
        {o.name: _box(o) for o in placed},
        {o.name: o.label for o in placed},
        -state.camera_height,
        room,
        ctx.config.physics.max_move if state.depth_source in MEASURED_SOURCES else None,
        None if layout is None or layout.ceiling_height is None else layout.ceiling_height - state.camera_height,
    )
    for obj in placed:
        s = supports[obj.name]
        obj.support = s.support
        if not np.allclose(s.correction, np.eye(4)):
            obj.place(
                "physics",
                s.correction @ obj.world_T(),
                support=1.0,
                dx=s.correction[0, 3],
                dy=s.correction[1, 3],
                dz=s.correction[2, 3],
                scale=float(s.correction[0, 0]),
            )
    boxes = [_box(o) for o in placed]
    result = settle(boxes, -state.camera_height, ctx.config.physics.max_move, room)
    still = {i for pair in result.overlaps for i in pair}
    for k, obj in enumerate(placed):
        move = result.moves[k]
        if np.linalg.norm(move) < 1e-9 and k not in still:
            continue
        T = obj.world_T().copy()
        T[:3, 3] += move
        obj.place(
            "physics",
            T,
            dx=move[0],
            dy=move[1],
            dz=move[2],
            floor=float(result.on_floor[k]),
            clamped=float(result.clamped[k]),
            overlapping=float(k in still),
        )
    return {"objects": state.objects}
