"""Preprocessing stage (paper section 3.2.1): distortion-free crops of every instance,
straight from the full-resolution panorama.

Per instance: the aligner crop (the object on white, its mask, its camera and the crop
of depth when there is depth) and the generator crop (RGBA, the object recentred to
fill `fill` of the square).
"""

from __future__ import annotations

import numpy as np

from pipeline.geometry import crop_for_mask, perspective_crops, ray_length_to_zdepth
from pipeline.scene import CropView, ObjectResult
from pipeline.stages.base import PipelineState, StageContext, StageOutput, run_per_object


def crop_instance(
    rgb: np.ndarray,
    mask: np.ndarray,
    depth: np.ndarray | None,
    size: int,
    margin: float,
    fill: float,
    camera_height: float | None = None,
) -> CropView:
    """Crops of one instance; `rgb` (H, 2H, 3) uint8, `mask` (H, 2H) bool, `depth` ray length or None;
    camera_height (metres above the floor) is kept with the depth (see `CropView`)."""
    lon, lat, fov = crop_for_mask(mask, margin=margin)
    # nearest for depth: bilinear would blend foreground and background across object edges
    views = [(rgb, "bilinear"), (mask, "nearest")] + ([] if depth is None else [(depth.astype(np.float32), "nearest")])
    (image, m, *ray), camera = perspective_crops(views, lon, lat, fov, size)
    image[~m] = 255
    crop_depth = None if depth is None else ray_length_to_zdepth(ray[0], camera).astype(np.float32)
    # generator crop: the same object filling `fill` of the frame
    glon, glat, gfov = crop_for_mask(mask, margin=1.0 / fill - 1.0)
    (g_rgb, g_m), g_cam = perspective_crops([(rgb, "bilinear"), (mask, "nearest")], glon, glat, gfov, size)
    rgba = np.concatenate([g_rgb, (g_m * 255).astype(np.uint8)[..., None]], axis=2)
    return CropView(
        lon, lat, fov, camera, image, m, rgba, g_cam, crop_depth, None if crop_depth is None else camera_height
    )


def run(state: PipelineState, ctx: StageContext) -> StageOutput:
    cfg = ctx.config.crops
    pano = state.inputs.panorama
    # the segment stage gave every instance a mask
    masks = {i.name: i.mask for i in state.inputs.instances if i.mask is not None}
    crops: dict[str, CropView] = {}

    def one(obj: ObjectResult) -> None:
        crops[obj.name] = crop_instance(
            pano.rgb, masks[obj.name], state.depth, cfg.size, cfg.margin, cfg.fill, state.camera_height
        )

    run_per_object(ctx, state, one)
    return {"crops": crops, "objects": state.objects}
