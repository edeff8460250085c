"""The retrieval query of one instance: its aligner crop's descriptor, metric depth
and occluders.

With crop depth, a pixel outside the mask is an occluder when it is OCCLUDER_MARGIN
nearer than the instance's nearest tenth: what hides the object rather than the floor
in front of it. The instance counts as occluded when occluders touch more than
OCCLUDED_SHARE of its outline, which is when its visible box is no longer its box.

With depth and the camera height, the query also knows its elevation: the height above
the floor of the lowest visible part (the BOTTOM_QUANTILE of the mask's points), which
tells an upper cabinet from a low shelf of the same shape, and its visible height (up
to the top quantile), which perspective cannot fake. Both are unknown (None) when the
bottom may be hidden: the mask touches the crop's lower border, or occluders lie just
below more than BOTTOM_HIDDEN of its bottom pixels (lower edge pixels within
BOTTOM_BAND_M of its lowest visible point), as under a floor lamp's pole behind a
sofa; the height also when the mask touches the upper border.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.generators.appearance import Appearance, describe, relief, unit_colour
from pipeline.generators.retrieval import MetricCues
from pipeline.generators.templates import TemplateSettings
from pipeline.scene import CropView

OCCLUDER_MARGIN = 0.1
OCCLUDED_SHARE = 0.05
#: Cells per side of the depth-relief map (coarser than the silhouette: depth edges
#: are where a pixel of misalignment costs most).
RELIEF_GRID = 16
BOTTOM_QUANTILE = 0.005
#: The object's bottom pixels: within BOTTOM_BAND_M of its lowest visible point.
BOTTOM_BAND_M = 0.05
BOTTOM_HIDDEN = 0.3
#: Pixels below a bottom pixel searched for an occluder.
BOTTOM_GAP_PX = 4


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
    elevation_m: float | None = None
    height_m: float | None = None

    @property
    def side_m(self) -> float | None:
        """Side of the descriptor's square in metres at the median depth (None without depth)."""
        return None if self.depth_m is None else self.appearance.side_px * self.depth_m / self.focal_px

    @property
    def cues(self) -> MetricCues:
        """The metric cues retrieval scores (all None without depth)."""
        return MetricCues(self.side_m, self.elevation_m, self.height_m)


def _outline_occluded(mask: np.ndarray, occluder: np.ndarray) -> float:
    """Share of the mask's outline pixels with an occluder among their 8 neighbours."""
    kernel = np.ones((3, 3), np.uint8)
    outline = mask & ~cv2.erode(mask.astype(np.uint8), kernel).astype(bool)
    near = cv2.dilate(occluder.astype(np.uint8), kernel).astype(bool)
    return float((outline & near).sum()) / max(int(outline.sum()), 1)


def floor_heights(view: CropView, inside: np.ndarray) -> np.ndarray:
    """(h, w) height above the floor (metres) of the `inside` pixels lifted by the crop
    depth, NaN elsewhere."""
    if view.depth is None or view.camera_height is None:
        raise ValueError("floor heights need the crop's depth and camera height")
    out = np.full(inside.shape, np.nan, np.float32)
    rays = view.camera.pixel_rays(np.float32)[inside] * view.depth[inside][:, None]
    out[inside] = rays @ view.camera.c2w[2, :3].astype(np.float32) + float(view.camera.c2w[2, 3] + view.camera_height)
    return out


def vertical_extent(heights: np.ndarray, occluder: np.ndarray) -> tuple[float | None, float | None]:
    """(bottom, top) of the visible object from its (h, w) `floor_heights`: their
    BOTTOM_QUANTILE and 1 - BOTTOM_QUANTILE; (None, None) when the bottom may be hidden
    (module docstring), the top None when the mask touches the upper border."""
    inside = np.isfinite(heights)
    bottom, top = (float(x) for x in np.quantile(heights[inside], [BOTTOM_QUANTILE, 1.0 - BOTTOM_QUANTILE]))
    h = inside.shape[0]
    if inside[-1].any():
        return None, None  # cut by the crop's lower border
    edge = inside & ~np.vstack([inside[1:], np.zeros_like(inside[:1])])  # nothing of it below
    rows, cols = np.nonzero(edge & (heights <= bottom + BOTTOM_BAND_M))
    if len(rows) == 0:
        return None, None
    below = np.zeros(len(rows), bool)
    for gap in range(1, BOTTOM_GAP_PX + 1):
        below |= occluder[np.minimum(rows + gap, h - 1), cols]
    if float(below.mean()) > BOTTOM_HIDDEN:
        return None, None
    return bottom, None if inside[0].any() else top


def crop_query(view: CropView, settings: TemplateSettings) -> Query:
    """The query of a crop (mask, colours, and with depth: occluders and metric size)."""
    mask = np.asarray(view.mask, bool)
    known = np.ones_like(mask)
    depth_m = elevation_m = height_m = None
    occluded = False
    if view.depth is not None:
        measured = mask & np.isfinite(view.depth) & (view.depth > 0)
        inside = view.depth[measured]
        if len(inside):
            depth_m = float(np.median(inside))
            near = float(np.quantile(inside, 0.1))
            with np.errstate(invalid="ignore"):
                occluder = ~mask & (view.depth < near - OCCLUDER_MARGIN)
            known = ~occluder
            occluded = _outline_occluded(mask, occluder) > OCCLUDED_SHARE
            if view.camera_height is not None:
                heights = floor_heights(view, measured)
                elevation_m, top = vertical_extent(heights, occluder)
                height_m = None if top is None or elevation_m is None else top - elevation_m
    d = describe(mask, view.image, known, grid=settings.grid, colour_grid=settings.colour_grid)
    focal = float(view.camera.K[0, 0])
    rel = rel_cover = None
    if depth_m is not None and view.depth is not None:
        rel, rel_cover = relief(view.depth, measured, d.square, d.side_px * depth_m / focal, RELIEF_GRID)
    return Query(
        d,
        mask,
        known,
        unit_colour(view.image),
        focal,
        depth_m,
        occluded,
        rel,
        rel_cover,
        None if depth_m is None else np.asarray(view.depth, np.float32),
        elevation_m,
        height_m,
    )
