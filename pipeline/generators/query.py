"""The retrieval query of one instance: its aligner crop's descriptor, metric depth
and occluders.

With crop depth, a pixel outside the mask is an occluder when it is OCCLUDER_MARGIN
nearer than the instance's nearest tenth: what hides the object rather than the floor
in front of it. The instance counts as occluded when occluders touch more than
OCCLUDED_SHARE of its outline, which is when its visible box is no longer its box.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.generators.appearance import Appearance, describe, relief, unit_colour
from pipeline.generators.templates import TemplateSettings
from pipeline.scene import CropView

OCCLUDER_MARGIN = 0.1
OCCLUDED_SHARE = 0.05
#: Cells per side of the depth-relief map (coarser than the silhouette: depth edges
#: are where a pixel of misalignment costs most).
RELIEF_GRID = 16


@dataclass(frozen=True)
class Query:
    """appearance: the bounding-box descriptor; mask, known (h, w) bool (known: not an
    occluder); image (h, w, 3) float32 in [0, 1]; focal_px: the crop's focal length;
    depth_m: the mask's median z-depth (None without depth); occluded: see module."""

    appearance: Appearance
    mask: np.ndarray
    known: np.ndarray
    image: np.ndarray
    focal_px: float
    depth_m: float | None
    occluded: bool
    relief: np.ndarray | None = None
    relief_cover: np.ndarray | None = None
    depth: np.ndarray | None = None

    @property
    def side_m(self) -> float | None:
        """Side of the descriptor's square in metres at the median depth (None without depth)."""
        return None if self.depth_m is None else self.appearance.side_px * self.depth_m / self.focal_px


def _outline_occluded(mask: np.ndarray, occluder: np.ndarray) -> float:
    """Share of the mask's outline pixels with an occluder among their 8 neighbours."""
    kernel = np.ones((3, 3), np.uint8)
    outline = mask & ~cv2.erode(mask.astype(np.uint8), kernel).astype(bool)
    near = cv2.dilate(occluder.astype(np.uint8), kernel).astype(bool)
    return float((outline & near).sum()) / max(int(outline.sum()), 1)


def crop_query(view: CropView, settings: TemplateSettings) -> Query:
    """The query of a crop (mask, colours, and with depth: occluders and metric size)."""
    mask = np.asarray(view.mask, bool)
    known = np.ones_like(mask)
    depth_m = None
    occluded = False
    if view.depth is not None:
        inside = view.depth[mask]
        inside = inside[np.isfinite(inside) & (inside > 0)]
        if len(inside):
            depth_m = float(np.median(inside))
            near = float(np.quantile(inside, 0.1))
            with np.errstate(invalid="ignore"):
                occluder = ~mask & (view.depth < near - OCCLUDER_MARGIN)
            known = ~occluder
            occluded = _outline_occluded(mask, occluder) > OCCLUDED_SHARE
    d = describe(mask, view.image, known, grid=settings.grid, colour_grid=settings.colour_grid)
    focal = float(view.camera.K[0, 0])
    rel = rel_cover = None
    if depth_m is not None:
        inside = mask & np.isfinite(view.depth) & (view.depth > 0)
        rel, rel_cover = relief(view.depth, inside, d.square, d.side_px * depth_m / focal, RELIEF_GRID)
    return Query(d, mask, known, unit_colour(view.image), focal, depth_m, occluded, rel, rel_cover,
                 None if depth_m is None else np.asarray(view.depth, np.float32))
