"""What the mesh ray caster returns for one camera."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.geometry.camera import EquirectCamera, PinholeCamera

Camera = PinholeCamera | EquirectCamera


@dataclass(frozen=True)
class RenderResult:
    """One rendered view, all arrays H x W (the camera's image size).

    rgb       (H, W, 3) float32 in [0, 1]: shaded colour composited over the background.
    albedo    (H, W, 3) float32 in [0, 1]: unshaded surface colour over the background.
    depth     (H, W) float32 metres: z-depth for a pinhole camera, ray length for an
              equirectangular one (conventions 2-3); inf where no surface is hit.
    instance  (H, W) int32: instance id of the surface hit by the pixel-centre ray, -1 for none.
    normal    (H, W, 3) float32: unit world-frame normal of the surface hit by the
              pixel-centre ray, turned to face the camera; zeros where nothing is hit.
    alpha     (H, W) float32 in [0, 1]: coverage, 0/1 at pixel centres, or the hit
              fraction of the sub-pixel rays when rendered with supersampling.
    camera    the camera it was rendered with.

    depth, instance and normal always come from the exact pixel-centre ray, so they are
    never blended across edges; rgb, albedo and alpha are averaged over the sub-pixel
    rays when supersampling.
    """

    rgb: np.ndarray
    albedo: np.ndarray
    depth: np.ndarray
    instance: np.ndarray
    normal: np.ndarray
    alpha: np.ndarray
    camera: Camera

    @property
    def mask(self) -> np.ndarray:
        """(H, W) bool: a surface is hit at the pixel centre."""
        return self.instance >= 0
