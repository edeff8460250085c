"""Gallery sheet of a synthetic scene folder: panorama, mask overlay and floor plan."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image

from pipeline.preview import mask_overlay, topdown


def gallery_sheet(scene_dir: str | Path) -> np.ndarray:
    """(H, 2H + H, 3) uint8: the panorama above its mask overlay, the floor plan beside."""
    scene_dir = Path(scene_dir)
    gt = json.loads((scene_dir / "gt.json").read_text())
    pano = np.asarray(Image.open(scene_dir / gt["panorama"]).convert("RGB"))
    masks = [np.asarray(Image.open(scene_dir / i["mask"])) > 127 for i in gt["instances"]]
    over = mask_overlay(pano, masks)
    H = pano.shape[0]
    plan = topdown(
        np.array(gt["room"]["polygon"]),
        [i["box"] for i in gt["instances"]],
        [i["name"] for i in gt["instances"]],
        size=2 * H,
    )
    left = np.concatenate([pano, over], axis=0)
    return np.concatenate([left, plan], axis=1)
