"""What the network reads for one object, in training and in the align backend alike.

`object_views`: the crop (resized to the model's side) and the asset's reference
renders, as arrays. `network_inputs`: a batch of those as the model's tensors, with the
known cameras encoded (`decode.condition_encodings`) and depth marked known where a
frame has any.
"""

from __future__ import annotations

import numpy as np
import torch

from models.avggt.decode import condition_encodings
from models.avggt.pose_encoding import camera_fov


def resized_crop(view, side: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A CropView's image (side, side, 3) float32 [0, 1] (white outside the mask), mask
    (side, side) bool and z-depth (side, side) float32 metres inside the mask, NaN
    elsewhere or without depth. Resizing keeps the field of view, all the network reads
    of the crop camera."""
    import cv2

    image, mask = view.image, view.mask
    depth = np.full(mask.shape, np.nan, np.float32) if view.depth is None else view.depth.astype(np.float32)
    if image.shape[0] != side or image.shape[1] != side:
        image = cv2.resize(image, (side, side), interpolation=cv2.INTER_AREA)
        mask = cv2.resize(mask.astype(np.uint8), (side, side), interpolation=cv2.INTER_NEAREST) > 0
        depth = cv2.resize(depth, (side, side), interpolation=cv2.INTER_NEAREST)
    return image.astype(np.float32) / 255.0, mask, np.where(mask, depth, np.nan).astype(np.float32)


def object_views(view, mesh, side: int) -> dict[str, np.ndarray]:
    """One object's frames: images (1+V, side, side, 3), masks (1+V, side, side) bool,
    depths (1+V, side, side) NaN unknown (crop metres, renders asset units), crop_c2w
    (4, 4), crop_fov (2,), render_c2w (V, 4, 4), render_fov (V, 2)."""
    from pipeline.render.reference import render_reference_views

    refs = render_reference_views(mesh, side, background=(1.0, 1.0, 1.0))  # white, as the crop's background
    image, mask, depth = resized_crop(view, side)
    ref_depth = np.where(np.isfinite(refs.depths), refs.depths, np.nan).astype(np.float32)
    return {
        "images": np.concatenate([image[None], refs.images.astype(np.float32)]),
        "masks": np.concatenate([mask[None], refs.masks > 0.5]),
        "depths": np.concatenate([depth[None], ref_depth]),
        "crop_c2w": view.camera.c2w,
        "crop_fov": np.array(camera_fov(view.camera.K, view.camera.width, view.camera.height)),
        "render_c2w": np.stack([c.c2w for c in refs.cameras]),
        "render_fov": np.array([camera_fov(c.K, c.width, c.height) for c in refs.cameras]),
    }


def network_inputs(
    images: np.ndarray,
    depths: np.ndarray,
    crop_fov: torch.Tensor,
    render_c2w: torch.Tensor,
    render_fov: torch.Tensor,
    device: str | torch.device,
) -> dict[str, torch.Tensor]:
    """images [B, S, side, side, 3], depths [B, S, side, side] (numpy), the cameras as
    float64 tensors -> keyword arguments of `AlignmentVGGT.forward`."""
    b, s = images.shape[:2]
    return {
        "images": torch.as_tensor(images, dtype=torch.float32, device=device).permute(0, 1, 4, 2, 3).contiguous(),
        "pose_enc": condition_encodings(crop_fov, render_c2w, render_fov).float().to(device),
        "pose_known": torch.ones(b, s, dtype=torch.bool, device=device),
        "depth": torch.as_tensor(depths, dtype=torch.float32, device=device),
        "depth_known": torch.as_tensor(np.isfinite(depths).any(axis=(-1, -2)), device=device),
    }
