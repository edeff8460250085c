"""GrabCut segmentation of box prompts (the CPU backend `grabcut` of the segment stage).

OpenCV GrabCut on a distortion-free perspective crop around each box prompt's region
(`prompt_region`: the box's pixels, or for a box drawn on a tilted panorama those pixels
levelled with it), so the object is not bent by the equirectangular projection and a box
across the seam is one piece, initialised with the region's projection into the crop
(retried with a seed at its centre when the colour models find almost nothing), then
pasted back into the panorama (nearest), clipped to the region and cleared of specks.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from pipeline.config import SegmentConfig
from pipeline.errors import Pano3DError
from pipeline.geometry import crop_for_mask, paste_to_equirect, perspective_crop
from pipeline.io.boxes import box_region
from pipeline.scene import Instance, Panorama

#: Field of view added around the box so GrabCut sees background on every side.
CONTEXT_MARGIN = 0.5
#: Crop side bounds, pixels: at least enough for GrabCut's colour models; at most 768,
#: where one box takes about 2 s on a 2-core CPU (GrabCut's time grows with the area).
MIN_SIDE, MAX_SIDE = 96, 768
#: When GrabCut keeps less than this share of the box, its colour models could not tell
#: the object from its surroundings (a white sink on a white wall, a chair before a table
#: of its wood); it is rerun with the box centre marked as certain foreground, since a
#: tight box's centre is usually on the object (this lifts the synthetic-room mean IoU
#: from 0.82 to 0.87 and removes the empty masks).
RETRY_SHARE = 0.15
#: Size of that certain-foreground ellipse, as a fraction of the box's width and height.
SEED_FRACTION = 1.0 / 3.0
#: Connected pieces of a GrabCut mask smaller than this share of it are specks (a
#: pixel of the object's colour elsewhere in the region), not parts of the object:
#: they are dropped, since one stray pixel low in the view is a floor contact far
#: away that can move a wall of the room (`pipeline.priors.floor`).
SPECK_SHARE = 0.01
#: GrabCut draws its colour-model initialisation at random; a fixed seed makes masks
#: reproducible (and checkpoints meaningful).
SEED = 0


def _crop_side(fov_deg: float, pano_height: int) -> int:
    """Square crop side that samples the panorama at its own resolution at the centre
    (2H / (2 pi) pixels per radian), within [MIN_SIDE, MAX_SIDE]."""
    side = 2 * pano_height / math.pi * math.tan(math.radians(fov_deg) / 2.0)
    return int(min(max(round(side), MIN_SIDE), MAX_SIDE))


def _run_grabcut(crop: np.ndarray, labels: np.ndarray, iterations: int) -> np.ndarray:
    """One cv2.grabCut call in mask mode on `labels` (updated in place); returns the
    (h, w) bool foreground."""
    cv2.setRNGSeed(SEED)
    # In mask mode OpenCV reads no rectangle; its stub wants one all the same.
    cv2.grabCut(crop, labels, (0, 0, 0, 0), np.zeros((1, 65)), np.zeros((1, 65)), iterations, cv2.GC_INIT_WITH_MASK)
    return np.isin(labels, (cv2.GC_FGD, cv2.GC_PR_FGD))


def prompt_region(inst: Instance, height: int) -> np.ndarray:
    """(H, 2H) bool: the pixels of a box-prompt instance's prompt in the panorama the
    stages see (its levelled region when the panorama was levelled, else its box's)."""
    if inst.region is not None:
        return inst.region
    if inst.box is None:
        raise Pano3DError(f"{inst.name}: a box-prompt instance without its box")
    return box_region(inst.box, height)


def grabcut_region(rgb: np.ndarray, region: np.ndarray, iterations: int) -> np.ndarray:
    """(H, 2H) bool mask of the object in a box prompt's `region` ((H, 2H) bool,
    `prompt_region`) of an (H, 2H, 3) uint8 panorama.

    Raises Pano3DError when the region is too wide for one perspective crop.
    """
    H = rgb.shape[0]
    lon, lat, fov = crop_for_mask(region, margin=CONTEXT_MARGIN)
    side = _crop_side(fov, H)
    crop, camera = perspective_crop(rgb, lon, lat, fov, side)
    inside, _ = perspective_crop(region, lon, lat, fov, side, interp="nearest")
    # GrabCut needs background pixels: keep a 1-pixel frame outside the region even
    # when the crop's fov hit its upper bound and the region fills it.
    inside[[0, -1], :] = False
    inside[:, [0, -1]] = False
    # The region itself is the probable foreground, not its bounding rectangle: in the
    # crop a box prompt's region is curved (a levelled one much), and what lies outside
    # it is what the user left out.
    labels = np.where(inside, cv2.GC_PR_FGD, cv2.GC_BGD).astype(np.uint8)
    fg = _run_grabcut(crop, labels.copy(), iterations)
    if fg.sum() < RETRY_SHARE * inside.sum():
        x0, y0, w, h = cv2.boundingRect(inside.astype(np.uint8))
        jj, ii = np.mgrid[:side, :side] + 0.5
        rx, ry = SEED_FRACTION * w / 2, SEED_FRACTION * h / 2
        seed = ((ii - (x0 + w / 2)) / rx) ** 2 + ((jj - (y0 + h / 2)) / ry) ** 2 <= 1.0
        labels[seed & inside] = cv2.GC_FGD
        fg = _run_grabcut(crop, labels, iterations)
    mask, _ = paste_to_equirect(fg, camera, pano_height=H, interp="nearest")
    return without_specks(mask & region)


def without_specks(mask: np.ndarray) -> np.ndarray:
    """(H, 2H) bool mask less its connected pieces (8-connected, across the seam too)
    smaller than SPECK_SHARE of its pixels."""
    total = int(mask.sum())
    if total == 0:
        return mask
    W = mask.shape[1]
    # Two copies side by side, so a piece across the seam is one piece.
    n, labels, stats, _ = cv2.connectedComponentsWithStats(np.tile(mask, (1, 2)).astype(np.uint8), connectivity=8)
    big = stats[:, cv2.CC_STAT_AREA] >= SPECK_SHARE * total
    big[0] = False
    keep: np.ndarray = big[labels]
    kept: np.ndarray = keep[:, :W] | keep[:, W:]
    return kept


def grabcut(panorama: Panorama, instances: list[Instance], config: SegmentConfig) -> list[Instance]:
    """The `grabcut` backend: a mask for every box-prompt instance (mask None)."""
    return [
        dataclasses.replace(
            inst, mask=grabcut_region(panorama.rgb, prompt_region(inst, panorama.height), config.iterations)
        )
        if inst.mask is None and inst.box is not None
        else inst
        for inst in instances
    ]
