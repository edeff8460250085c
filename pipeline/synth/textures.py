"""Procedural textures for synthetic room surfaces (seeded, deterministic).

Each function returns an (h, w, 3) uint8 image sized for a surface of the given
metric extent at `px_per_m` texels per metre, so one texture covers one surface with
no repetition: planks, tiles and plaster keep their real-world size on any surface.
"""

from __future__ import annotations

import cv2
import numpy as np


def _size(width_m: float, height_m: float, px_per_m: float) -> tuple[int, int]:
    return max(8, int(round(height_m * px_per_m))), max(8, int(round(width_m * px_per_m)))


def _low_freq_noise(rng: np.random.Generator, h: int, w: int, cells: int) -> np.ndarray:
    """Smooth noise in [-1, 1], (h, w): a coarse random grid upsampled bicubically."""
    ch, cw = max(2, h * cells // max(h, w)), max(2, w * cells // max(h, w))
    grid = rng.uniform(-1.0, 1.0, (ch, cw)).astype(np.float32)
    return np.clip(cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC), -1.0, 1.0)


def plaster(
    rng: np.random.Generator, width_m: float, height_m: float, px_per_m: float = 48.0, base: np.ndarray | None = None
) -> np.ndarray:
    """Painted plaster: one colour with low-frequency shading variation and fine grain."""
    h, w = _size(width_m, height_m, px_per_m)
    if base is None:
        base = rng.choice(
            np.array(
                [[236, 230, 218], [222, 226, 230], [240, 236, 226], [214, 222, 208], [230, 214, 200], [200, 210, 222]],
                dtype=np.float32,
            )
        )
    shade = 1.0 + 0.05 * _low_freq_noise(rng, h, w, 6) + 0.015 * rng.standard_normal((h, w)).astype(np.float32)
    return np.clip(base[None, None, :] * shade[..., None], 0, 255).astype(np.uint8)


def wood_floor(rng: np.random.Generator, width_m: float, depth_m: float, px_per_m: float = 64.0) -> np.ndarray:
    """Wooden planks along the texture's x axis: per-plank tone, grain and dark seams."""
    h, w = _size(width_m, depth_m, px_per_m)
    base = rng.choice(np.array([[150, 102, 64], [182, 138, 92], [120, 80, 50], [196, 160, 116]], dtype=np.float32))
    plank_w = max(4, int(0.16 * px_per_m))
    plank_len = max(8, int(1.2 * px_per_m))
    rows = np.arange(h)[:, None] // plank_w
    offset = (rows * 7919 % 13) * plank_len // 13
    cols = (np.arange(w)[None, :] + offset) // plank_len
    plank_id = rows * 1000 + cols
    _, inverse = np.unique(plank_id, return_inverse=True)
    tone = rng.uniform(0.82, 1.12, inverse.max() + 1).astype(np.float32)[inverse.reshape(h, w)]
    grain = 1.0 + 0.06 * np.sin(np.arange(w)[None, :] * 0.9 + 3.0 * _low_freq_noise(rng, h, w, 24))
    img = base[None, None, :] * (tone * grain)[..., None]
    seam = (np.arange(h)[:, None] % plank_w == 0) | ((np.arange(w)[None, :] + offset) % plank_len == 0)
    img[seam] *= 0.55
    return np.clip(img, 0, 255).astype(np.uint8)


def tiles(
    rng: np.random.Generator, width_m: float, height_m: float, px_per_m: float = 64.0, tile_m: float | None = None
) -> np.ndarray:
    """Square ceramic tiles with light grout lines and slight per-tile variation."""
    h, w = _size(width_m, height_m, px_per_m)
    tile_m = tile_m or float(rng.choice([0.2, 0.3, 0.45, 0.6]))
    t = max(4, int(tile_m * px_per_m))
    base = rng.choice(
        np.array(
            [[226, 226, 220], [180, 186, 190], [214, 204, 186], [120, 130, 138], [238, 240, 242]], dtype=np.float32
        )
    )
    ty, tx = np.arange(h)[:, None] // t, np.arange(w)[None, :] // t
    tone = rng.uniform(0.94, 1.04, ((h // t) + 2, (w // t) + 2)).astype(np.float32)[ty, tx]
    img = base[None, None, :] * tone[..., None]
    grout = (np.arange(h)[:, None] % t < 2) | (np.arange(w)[None, :] % t < 2)
    img[grout] = np.array([200, 200, 196], dtype=np.float32) * 0.8
    return np.clip(img, 0, 255).astype(np.uint8)


def door(rng: np.random.Generator, width_m: float = 0.9, height_m: float = 2.05, px_per_m: float = 64.0) -> np.ndarray:
    """A panelled wooden door with a darker frame."""
    h, w = _size(width_m, height_m, px_per_m)
    base = rng.choice(np.array([[120, 84, 56], [236, 232, 224], [96, 70, 50], [180, 150, 110]], dtype=np.float32))
    img = np.tile(base, (h, w, 1))
    f = max(2, int(0.06 * px_per_m))
    img[:f] *= 0.7
    img[:, :f] *= 0.7
    img[:, -f:] *= 0.7
    for y0, y1 in ((0.1, 0.45), (0.55, 0.92)):
        a, b = int(y0 * h), int(y1 * h)
        img[a:b, int(0.18 * w) : int(0.82 * w)] *= 0.88
    knob_y, knob_x = int(0.5 * h), int(0.85 * w)
    img[knob_y - 2 : knob_y + 2, knob_x - 2 : knob_x + 2] = [200, 190, 120]
    return np.clip(img, 0, 255).astype(np.uint8)


def window(rng: np.random.Generator, width_m: float = 1.2, height_m: float = 1.2, px_per_m: float = 64.0) -> np.ndarray:
    """A window: white frame and mullions around bright sky-blue panes."""
    h, w = _size(width_m, height_m, px_per_m)
    sky = np.array([180, 210, 236], dtype=np.float32)
    grad = np.linspace(1.05, 0.9, h, dtype=np.float32)[:, None, None]
    img = np.broadcast_to(sky, (h, w, 3)) * grad
    frame = np.array([245, 245, 242], dtype=np.float32)
    f = max(2, int(0.05 * px_per_m))
    img = img.copy()
    img[:f], img[-f:], img[:, :f], img[:, -f:] = frame, frame, frame, frame
    img[h // 2 - f // 2 : h // 2 + f // 2 + 1] = frame
    img[:, w // 2 - f // 2 : w // 2 + f // 2 + 1] = frame
    return np.clip(img, 0, 255).astype(np.uint8)
