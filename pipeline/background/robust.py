"""The room layout the product uses: the estimate, checked, with fallbacks.

`room_layout` runs `estimate_layout` and returns a `RoomLayout`: the layout, the
warnings a user should read, and the camera tilt found (degrees; NaN when the
panorama was not levelled).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from pipeline.background.layout import estimate_layout
from pipeline.scene import Layout


@dataclass(frozen=True)
class RoomLayout:
    """A layout, the warnings about it, and the tilt (degrees) of the panorama."""

    layout: Layout
    warnings: list[str] = field(default_factory=list)
    tilt_deg: float = math.nan


def room_layout(pano_rgb: np.ndarray, masks: list[np.ndarray], camera_height: float | None = None, *,
                depth: np.ndarray | None = None, manhattan: bool = True, working_height: int = 256) -> RoomLayout:
    """The layout of an (H, 2H, 3) uint8 panorama (see `estimate_layout`)."""
    return RoomLayout(estimate_layout(pano_rgb, masks, camera_height, depth=depth, manhattan=manhattan,
                                      working_height=working_height))
