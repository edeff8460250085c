"""Depth stage: where the metric depth of the panorama comes from.

`given`: the input's depth file (ray length, conventions section 2); an error without
one. `none`: no depth (aligners that need it fail their objects with a message).
`auto` (default): `given` when the input has depth, else `none` until the CPU depth
prior arrives.
"""

from __future__ import annotations

from pipeline.errors import Pano3DError


def given(state, ctx) -> dict:
    depth = state.inputs.panorama.depth
    if depth is None:
        raise Pano3DError("depth.backend=given needs a depth input; pass --depth FILE (16-bit PNG in mm, "
                          ".npy or .exr in metres) or use depth.backend=auto")
    return {"depth": depth, "depth_source": "given"}


def none(state, ctx) -> dict:
    return {"depth": None, "depth_source": "none"}


def auto(state, ctx) -> dict:
    if state.inputs.panorama.depth is not None:
        return given(state, ctx)
    return none(state, ctx)
