"""The floor-plan preview keeps every label inside the image."""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw

from pipeline.preview import topdown


def test_topdown_labels_near_the_edge_are_not_cut_off():
    room = np.array([[-2.0, -2.0], [2.0, -2.0], [2.0, 2.0], [-2.0, 2.0]])
    label = "bathroom_cabinet_12"
    # An object at the plan's right edge: its label would start at its centre and run out.
    box = {"centre": [1.9, 0.0, 0.4], "extents": [0.2, 0.2, 0.8], "yaw": 0.0}
    img = topdown(room, [box], [label], size=256)
    ink = np.any(img != topdown(room, [box], [""], size=256), axis=2)  # the label's pixels
    width = ImageDraw.Draw(Image.new("RGB", (1, 1))).textlength(label)
    cols = np.flatnonzero(ink.any(axis=0))
    assert cols.size and cols.max() < img.shape[1] - 1
    assert cols.max() - cols.min() + 1 >= 0.9 * width, "the label is cut at the image edge"
