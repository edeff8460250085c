"""Scoring a view against an occluded instance, where the visible box is not the box.

With crop depth the asset's catalogue size fixes how large its view must appear in
the crop: a square of side L = side * scale * f / z pixels (side in asset units at
the view's median depth, scale its metres per unit, f the crop's focal length, z the
instance's median depth). The view's G x G silhouette is slid over the crop region
around the visible box, resampled to cells of L / G pixels, and the position with the
best IoU over the cells not hidden by occluders wins; colours are compared there.
Positions are only those where the view's square holds the whole visible box: an
occluder hides part of an object, it never makes it larger.
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.generators.appearance import mask_box, mean_lab, region, relief, resize
from pipeline.generators.query import Query
from pipeline.generators.retrieval import colour_similarity, relief_similarity

#: Free cells of slack around the visible box (absorbs the size prior's error).
SLACK_CELLS = 2


def correlate_valid(image: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """The cross-correlation of `image` with a smaller `kernel` where the kernel lies wholly
    inside (scipy.signal.correlate's mode "valid"), in their dtype. Written out: the
    windows are a few dozen cells, and scipy.signal's import alone costs a job 1.1 s."""
    windows = np.lib.stride_tricks.sliding_window_view(image, kernel.shape)
    return np.tensordot(windows, kernel, axes=((2, 3), (0, 1)))


def occluded_score(
    query: Query,
    silhouette: np.ndarray,
    lab: np.ndarray,
    cover: np.ndarray,
    side: float,
    scale: float,
    rel: np.ndarray | None = None,
    rel_cover: np.ndarray | None = None,
) -> float | None:
    """Score in [0, 1] of one view (silhouette (G, G), lab (Gc, Gc, 3), cover (Gc, Gc),
    side in asset units) against an occluded query; None when the view would not be
    larger than the visible part (the bounding-box score applies then) or without depth.
    rel, rel_cover: the view's depth relief (`appearance.relief`), compared with the
    crop's in the same window when given."""
    if query.depth_m is None:
        return None
    G = silhouette.shape[0]
    L = side * scale * query.focal_px / query.depth_m
    x0, y0, x1, y1 = mask_box(query.mask)
    if L <= 1.05 * max(x1 - x0, y1 - y0):
        return None
    cell = L / G
    fx, fy = x1 - L - SLACK_CELLS * cell, y1 - L - SLACK_CELLS * cell
    nx = int(round((2 * L - (x1 - x0)) / cell)) + 2 * SLACK_CELLS
    ny = int(round((2 * L - (y1 - y0)) / cell)) + 2 * SLACK_CELLS
    X, Y = int(math.floor(fx)), int(math.floor(fy))
    W, H = max(int(round(nx * cell)), nx), max(int(round(ny * cell)), ny)
    mask = resize(region(query.mask.astype(np.float32), X, Y, W, H), nx, ny)
    known = resize(region(query.known.astype(np.float32), X, Y, W, H), nx, ny)  # 0 off the crop
    wq = mask * known
    inter = correlate_valid(wq, silhouette)
    area = correlate_valid(known, silhouette)
    iou = inter / np.maximum(wq.sum() + area - inter, 1e-6)
    oy, ox = np.unravel_index(int(np.argmax(iou)), iou.shape)
    wx, wy, side_px = X + int(round(ox * W / nx)), Y + int(round(oy * H / ny)), max(int(round(L)), 1)
    q_lab, q_cover = mean_lab(
        region(query.mask.astype(np.float32), wx, wy, side_px, side_px),
        region(query.image, wx, wy, side_px, side_px),
        lab.shape[0],
    )
    colour = colour_similarity(lab.reshape(-1, 3), cover.reshape(-1), q_lab.reshape(-1, 3), q_cover.reshape(-1))
    out = float(iou[oy, ox] * colour)
    if rel is not None and rel_cover is not None and query.depth is not None:  # given together
        inside = query.mask & np.isfinite(query.depth) & (query.depth > 0)
        q_rel, q_cover = relief(
            query.depth, inside, (wx, wy, side_px), side_px * query.depth_m / query.focal_px, rel.shape[0]
        )
        out *= relief_similarity(rel, rel_cover, q_rel, q_cover)
    return out
