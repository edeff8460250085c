"""Augmentation of the crop frame (frame 0); the renders are the product's own and stay as they are.

Each one imitates what a real panorama does to an aligner crop (white outside the
instance mask, depth only inside it):
- occlusion: a rectangle over part of the object leaves the mask (an occluder in front
  of it, which the crop stage whitens), with its depth;
- mask erosion: a segmenter's mask that falls short of the object's outline;
- colour: lighting and white balance (brightness, contrast, per-channel gain) on the
  object's pixels;
- depth dropout: a crop without depth (a panorama given without it), so the network
  also learns from the images and cameras alone.
A numpy Generator drives everything, so a step's augmentation follows from its seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Augment:
    occlusion: float = 0.3  # probability per sample
    occlusion_size: tuple[float, float] = (0.15, 0.45)  # rectangle side over the object's box side
    erosion: float = 0.3
    erosion_px: tuple[int, int] = (1, 2)
    colour: float = 0.8
    brightness: float = 0.25
    contrast: float = 0.2
    gain: float = 0.1
    depth_dropout: float = 0.1

    def __call__(
        self, image: np.ndarray, mask: np.ndarray, depth: np.ndarray, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """image (H, W, 3) float [0, 1], mask (H, W) bool, depth (H, W) NaN unknown -> augmented copies."""
        image, mask, depth = image.copy(), mask.copy(), depth.copy()
        if rng.random() < self.colour and mask.any():
            obj = image[mask]
            mean = obj.mean(0, keepdims=True)
            obj = (obj - mean) * rng.uniform(1 - self.contrast, 1 + self.contrast) + mean
            obj = obj * rng.uniform(1 - self.brightness, 1 + self.brightness)
            obj = obj * rng.uniform(1 - self.gain, 1 + self.gain, size=(1, 3))
            image[mask] = np.clip(obj, 0.0, 1.0)
        if rng.random() < self.erosion:
            import cv2

            k = int(rng.integers(self.erosion_px[0], self.erosion_px[1] + 1))
            eroded = cv2.erode(mask.astype(np.uint8), np.ones((2 * k + 1, 2 * k + 1), np.uint8)) > 0
            if eroded.sum() >= 0.3 * mask.sum():  # never erase a thin object altogether
                mask = eroded
        if rng.random() < self.occlusion and mask.any():
            rows, cols = np.nonzero(mask)
            r0, r1, c0, c1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
            h = max(1, int((r1 - r0) * rng.uniform(*self.occlusion_size)))
            w = max(1, int((c1 - c0) * rng.uniform(*self.occlusion_size)))
            top = int(rng.integers(r0, max(r0 + 1, r1 - h + 1)))
            left = int(rng.integers(c0, max(c0 + 1, c1 - w + 1)))
            hidden = np.zeros_like(mask)
            hidden[top : top + h, left : left + w] = True
            if (mask & ~hidden).sum() >= 0.3 * mask.sum():
                mask &= ~hidden
        image[~mask] = 1.0
        depth[~mask] = np.nan
        if rng.random() < self.depth_dropout:
            depth[:] = np.nan
        return image, mask, depth


NONE = Augment(occlusion=0.0, erosion=0.0, colour=0.0, depth_dropout=0.0)
