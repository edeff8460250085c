"""Preview images for people: instance outlines over a panorama, and a floor plan.

Pure drawing on numpy / PIL; used by the synthetic-room gallery and the pipeline's
preview stage.
"""

from __future__ import annotations

import colorsys
import math

import cv2
import numpy as np
from PIL import Image, ImageDraw


def palette(n: int) -> list[tuple[int, int, int]]:
    """n well-separated bright colours (golden-angle hues)."""
    out = []
    for k in range(n):
        r, g, b = colorsys.hsv_to_rgb((k * 0.618033988749895) % 1.0, 0.85, 1.0)
        out.append((int(r * 255), int(g * 255), int(b * 255)))
    return out


def mask_overlay(
    pano: np.ndarray, masks: list[np.ndarray], colors=None, fill: float = 0.35, thickness: int = 2
) -> np.ndarray:
    """(H, W, 3) uint8 panorama with each (H, W) bool mask tinted and outlined in its colour.

    Outlines are found on a horizontally wrap-padded mask so that an object across the
    seam is not cut by a false edge at the image border.
    """
    out = pano.astype(np.float32).copy()
    colors = colors or palette(len(masks))
    pad = thickness + 1
    for m, c in zip(masks, colors):
        m = np.asarray(m, bool)
        out[m] = out[m] * (1 - fill) + np.array(c, np.float32) * fill
        wrapped = np.concatenate([m[:, -pad:], m, m[:, :pad]], axis=1).astype(np.uint8)
        edge = (wrapped - cv2.erode(wrapped, np.ones((2 * thickness + 1,) * 2, np.uint8))) > 0
        out[edge[:, pad:-pad]] = c
    return np.clip(out, 0, 255).astype(np.uint8)


def topdown(
    polygon: np.ndarray, boxes: list[dict], labels: list[str], size: int = 512, colors=None, camera_xy=(0.0, 0.0)
) -> np.ndarray:
    """Floor plan, (size, size, 3) uint8: room polygon, oriented object boxes with labels
    and the camera. boxes: dicts with centre (3,), extents (3,), yaw (radians); world
    x to the right, world y up the image."""
    polygon = np.asarray(polygon, dtype=np.float64)
    pts = [polygon] + [_box_corners(b) for b in boxes] + [np.asarray([camera_xy])]
    allp = np.concatenate(pts)
    lo, hi = allp.min(0) - 0.3, allp.max(0) + 0.3
    scale = (size - 20) / float((hi - lo).max())

    def px(p):
        p = np.atleast_2d(p)
        return [(10 + (x - lo[0]) * scale, size - 10 - (y - lo[1]) * scale) for x, y in p]

    img = Image.new("RGB", (size, size), (250, 250, 248))
    d = ImageDraw.Draw(img)
    d.polygon(px(polygon), fill=(236, 232, 224), outline=(60, 60, 60), width=3)
    colors = colors or palette(len(boxes))
    for b, label, c in zip(boxes, labels, colors):
        corners = px(_box_corners(b))
        d.polygon(corners, outline=c, width=2)
        front = np.asarray(b["centre"][:2]) + np.array([math.sin(b["yaw"]), -math.cos(b["yaw"])]) * b["extents"][1] / 2
        d.line(px(np.stack([b["centre"][:2], front])), fill=c, width=2)
        cx, cy = px(b["centre"][:2])[0]
        d.text(_inside(d, (cx + 3, cy - 5), label, size), label, fill=(20, 20, 20))
    cx, cy = px(camera_xy)[0]
    d.ellipse([cx - 5, cy - 5, cx + 5, cy + 5], fill=(220, 30, 30))
    d.line([(cx, cy), (cx, cy - 14)], fill=(220, 30, 30), width=2)  # +Y: the panorama's centre column
    return np.asarray(img)


def _inside(
    d: ImageDraw.ImageDraw, xy: tuple[float, float], text: str, size: int, margin: int = 2
) -> tuple[float, float]:
    """`xy` moved so that `text` drawn there stays inside the (size, size) image: a label
    of an object near the plan's edge is shifted in rather than cut off."""
    x0, y0, x1, y1 = d.textbbox(xy, text)
    dx = min(0.0, size - margin - x1) + max(0.0, margin - x0)
    dy = min(0.0, size - margin - y1) + max(0.0, margin - y0)
    return xy[0] + dx, xy[1] + dy


def _box_corners(b: dict) -> np.ndarray:
    c, e, yaw = np.asarray(b["centre"], dtype=np.float64), np.asarray(b["extents"], dtype=np.float64), b["yaw"]
    R = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    local = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * e[:2] / 2
    return local @ R.T + c[:2]
