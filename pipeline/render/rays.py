"""Camera rays of pixel centres and sub-pixel samples (conventions sections 2-3).

Sub-pixel offsets are in pixel units inside [0, 1)^2 with (0.5, 0.5) the pixel centre,
so offset (0.5, 0.5) reproduces the cameras' own pixel-centre rays exactly.
"""

from __future__ import annotations

import numpy as np

from pipeline.geometry.camera import EquirectCamera, PinholeCamera
from pipeline.geometry.equirect import pixel_to_direction

CENTRE = np.array([[0.5, 0.5]])


def subpixel_offsets(factor: int) -> np.ndarray:
    """(factor^2, 2) stratified offsets: the centres of a factor x factor sub-grid."""
    if factor < 1:
        raise ValueError(f"supersampling factor must be >= 1, got {factor}")
    k = (np.arange(factor) + 0.5) / factor
    ox, oy = np.meshgrid(k, k)
    return np.stack([ox.ravel(), oy.ravel()], axis=1)


def ray_directions(camera: PinholeCamera | EquirectCamera, offsets: np.ndarray = CENTRE) -> np.ndarray:
    """(S, 2) sub-pixel offsets -> (S, H, W, 3) float64 unit world-frame ray directions."""
    H, W = camera.height, camera.width
    i = np.arange(W, dtype=np.float64)
    j = np.arange(H, dtype=np.float64)
    x = i[None, None, :] + offsets[:, 0, None, None]  # (S, 1, W)
    y = j[None, :, None] + offsets[:, 1, None, None]  # (S, H, 1)
    R = camera.c2w[:3, :3]
    if isinstance(camera, PinholeCamera):
        K = camera.K
        d = np.empty((len(offsets), H, W, 3))
        d[..., 0] = (x - K[0, 2]) / K[0, 0]
        d[..., 1] = (y - K[1, 2]) / K[1, 1]
        d[..., 2] = 1.0
        d = d @ R.T
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        return d
    if isinstance(camera, EquirectCamera):
        x, y = np.broadcast_arrays(x, y)
        return pixel_to_direction(x, y, H) @ R.T
    raise TypeError(f"unsupported camera {type(camera).__name__}; use PinholeCamera or EquirectCamera")
