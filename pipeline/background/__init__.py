"""The empty room behind the objects (paper section 3.3), classical and CPU-only.

Modules, one idea each:

- `boundaries`: floor-wall and ceiling-wall boundary of every panorama column.
- `walls`: wall lines and the floor polygon fitted to those boundaries.
- `layout`: the layout backends (estimate from the image, given by a depth map, box
  fallback) returning `pipeline.scene.Layout`; `estimate_layout` is the entry point
  other stages call.
- `robust`: the layout the product uses (`room_layout`): the estimate, checked, with
  fallbacks.
- `surfaces`: ray length, surface id and normal of a layout seen from the camera
  (`layout_depth`: the layout depth map).
- `inpaint`: object removal (OpenCV, or per-surface fill using the layout).
- `splats`: background Gaussians on a Fibonacci sphere.
- `room_mesh`: the layout as one mesh textured with the panorama.
- `preview`: a Gaussian render of the scene from a step away from the camera.
"""

from pipeline.background.layout import box_layout, estimate_layout, layout_from_depth, occlusion_mask
from pipeline.background.robust import RoomLayout, room_layout
from pipeline.background.surfaces import layout_depth, ray_lengths

__all__ = [
    "RoomLayout",
    "box_layout",
    "estimate_layout",
    "layout_depth",
    "layout_from_depth",
    "occlusion_mask",
    "ray_lengths",
    "room_layout",
]
