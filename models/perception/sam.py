"""Box-prompted masks on one square tile with SAM (`transformers` `SamModel`),
preprocessing done here: the tile resized to the model's input side and
ImageNet-normalised (a square tile needs no padding), boxes scaled alike, one mask per
box (`multimask_output=False`, SAM's setting for box prompts), its logits resized back
to the tile and thresholded at 0.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

from models.perception.grounding import normalised


@torch.no_grad()
def masks_for_boxes(model, image: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(n, s, s) bool masks of n boxes ((n, 4) x0, y0, x1, y1 tile pixels) on an
    (s, s, 3) uint8 tile."""
    side = image.shape[0]
    if image.shape[1] != side:
        raise ValueError(f"SAM tiles are square here, got {image.shape[:2]}")
    if len(boxes) == 0:
        return np.zeros((0, side, side), bool)
    dev = next(model.parameters()).device
    size = int(model.config.vision_config.image_size)
    pixels = normalised(cv2.resize(image, (size, size), interpolation=cv2.INTER_LINEAR)).to(dev)
    prompt = torch.as_tensor(np.asarray(boxes, np.float32) * (size / side))[None].to(dev)
    out = model(pixel_values=pixels, input_boxes=prompt, multimask_output=False)
    logits = out.pred_masks[0, :, 0].float()  # (n, size / 4, size / 4)
    logits = torch.nn.functional.interpolate(logits[None], size=(side, side), mode="bilinear", align_corners=False)
    return (logits[0] > 0).cpu().numpy()
