"""Pinhole cameras (conventions section 3): OpenCV axes (x right, y down, z forward),
camera-to-world poses, intrinsics from a horizontal field of view.

For a W x H image with horizontal fov alpha: fx = fy = (W/2) / tan(alpha/2),
cx = W/2, cy = H/2; the ray of pixel (i, j)'s centre is R @ ((i+0.5-cx)/fx, (j+0.5-cy)/fy, 1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import DTypeLike

from pipeline.geometry.equirect import lonlat_to_direction


def intrinsics_from_fov(fov_deg: float, width: int, height: int) -> np.ndarray:
    """3x3 K for a horizontal field of view in degrees (square pixels, centred principal point)."""
    if not 0.0 < fov_deg < 180.0:
        raise ValueError(f"field of view must be in (0, 180) degrees, got {fov_deg}")
    f = (width / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def look_rotation(lon: float, lat: float) -> np.ndarray:
    """3x3 c2w rotation of Pi_persp(theta=lon, phi=lat) (radians), no roll.

    Columns: x_c = (cos lon, -sin lon, 0), z_c = d(lon, lat), y_c = z_c x x_c.
    """
    x_c = np.array([math.cos(lon), -math.sin(lon), 0.0])
    z_c = lonlat_to_direction(lon, lat)
    y_c = np.cross(z_c, x_c)
    return np.stack([x_c, y_c, z_c], axis=1)


@dataclass(frozen=True)
class PinholeCamera:
    """A pinhole camera: K (3, 3) pixels, c2w (4, 4) camera-to-world, image width x height."""

    K: np.ndarray
    c2w: np.ndarray
    width: int
    height: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "K", np.asarray(self.K, dtype=np.float64).reshape(3, 3))
        object.__setattr__(self, "c2w", np.asarray(self.c2w, dtype=np.float64).reshape(4, 4))
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    # -- constructors ------------------------------------------------------------------

    @classmethod
    def look(
        cls,
        lon_deg: float,
        lat_deg: float,
        fov_deg: float,
        width: int,
        height: int | None = None,
        position: tuple[float, float, float] | np.ndarray = (0.0, 0.0, 0.0),
    ) -> PinholeCamera:
        """Pi_persp(lon, lat, fov) at `position` (default the panorama centre)."""
        height = width if height is None else height
        c2w = np.eye(4)
        c2w[:3, :3] = look_rotation(math.radians(lon_deg), math.radians(lat_deg))
        c2w[:3, 3] = position
        return cls(intrinsics_from_fov(fov_deg, width, height), c2w, width, height)

    # -- derived -----------------------------------------------------------------------

    @property
    def w2c(self) -> np.ndarray:
        """4x4 world-to-camera extrinsic (the inverse of c2w)."""
        R = self.c2w[:3, :3]
        t = self.c2w[:3, 3]
        out = np.eye(4)
        out[:3, :3] = R.T
        out[:3, 3] = -R.T @ t
        return out

    @property
    def center(self) -> np.ndarray:
        """(3,) optical centre in world coordinates."""
        return self.c2w[:3, 3].copy()

    @property
    def fov_deg(self) -> float:
        """Horizontal field of view in degrees."""
        return math.degrees(2.0 * math.atan((self.width / 2.0) / self.K[0, 0]))

    def scaled(self, width: int, height: int | None = None) -> PinholeCamera:
        """Same camera at another resolution (intrinsics scaled to keep the field of view)."""
        height = round(self.height * width / self.width) if height is None else height
        S = np.diag([width / self.width, height / self.height, 1.0])
        return PinholeCamera(S @ self.K, self.c2w, width, height)

    def pixel_rays(self, dtype: DTypeLike = np.float64) -> np.ndarray:
        """(H, W, 3) camera-frame rays of the pixel centres with z = 1."""
        K = self.K
        i = (np.arange(self.width, dtype=dtype) + 0.5 - K[0, 2]) / K[0, 0]
        j = (np.arange(self.height, dtype=dtype) + 0.5 - K[1, 2]) / K[1, 1]
        rays = np.empty((self.height, self.width, 3), dtype=dtype)
        rays[..., 0] = i[None, :]
        rays[..., 1] = j[:, None]
        rays[..., 2] = 1.0
        return rays

    def world_rays(self, dtype: DTypeLike = np.float64) -> tuple[np.ndarray, np.ndarray]:
        """Ray origins (3,) and unit world directions (H, W, 3) of the pixel centres."""
        d = self.pixel_rays(dtype) @ self.c2w[:3, :3].T.astype(dtype)
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        return self.center.astype(dtype), d

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) world points -> (N, 2) continuous pixel coords (centre of pixel i at i+0.5), (N,) z depth."""
        p = np.asarray(points_world, dtype=np.float64) @ self.w2c[:3, :3].T + self.w2c[:3, 3]
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (p[:, :2] / z[:, None]) * self.K[[0, 1], [0, 1]] + self.K[[0, 1], [2, 2]]
        return uv, z

    def to_dict(self) -> dict[str, Any]:
        return {"K": self.K.tolist(), "c2w": self.c2w.tolist(), "width": self.width, "height": self.height}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PinholeCamera:
        return cls(np.array(d["K"]), np.array(d["c2w"]), d["width"], d["height"])


@dataclass(frozen=True)
class EquirectCamera:
    """An equirectangular camera: c2w (4, 4) and height; width = 2 x height (conventions section 2)."""

    c2w: np.ndarray
    height: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "c2w", np.asarray(self.c2w, dtype=np.float64).reshape(4, 4))
        object.__setattr__(self, "height", int(self.height))

    @property
    def width(self) -> int:
        return 2 * self.height

    @property
    def center(self) -> np.ndarray:
        return self.c2w[:3, 3].copy()

    def world_rays(self, dtype: DTypeLike = np.float64) -> tuple[np.ndarray, np.ndarray]:
        """Ray origin (3,) and unit world directions (H, W, 3) of the pixel centres."""
        from pipeline.geometry.equirect import pixel_grid_directions

        d = pixel_grid_directions(self.height, dtype) @ self.c2w[:3, :3].T.astype(dtype)
        return self.center.astype(dtype), d
