"""Equirectangular mapping (conventions section 2), numpy and torch.

An H x W panorama (W = 2H) has pixel (u, v) centred at (u + 0.5, v + 0.5):

    lon(u) = 2 pi ((u + 0.5) / W - 0.5)      in (-pi, pi), 0 at the centre column = +Y
    lat(v) = pi (0.5 - (v + 0.5) / H)        in (-pi/2, pi/2), up positive = +Z
    d(lon, lat) = (cos lat sin lon, cos lat cos lon, sin lat)

Pixel coordinates in this module are *continuous* (u, v) with the pixel centre at
integer + 0.5; `*_index` helpers convert to the array-index convention that samplers
such as ``cv2.remap`` use (centre of pixel k at k).
"""

from __future__ import annotations

import math
from typing import TypeVar

import numpy as np
import torch
from numpy.typing import DTypeLike

TWO_PI = 2.0 * math.pi


Lon = TypeVar("Lon", float, np.ndarray, torch.Tensor)


def wrap_lon(lon: Lon) -> Lon:
    """Longitude wrapped into [-pi, pi). Works on floats, numpy arrays and torch tensors."""
    wrapped: Lon = (lon + math.pi) % TWO_PI - math.pi
    return wrapped


def lonlat_to_direction(lon: np.ndarray | float, lat: np.ndarray | float) -> np.ndarray:
    """(...) lon, lat in radians -> (..., 3) unit directions in the world frame."""
    lon, lat = np.broadcast_arrays(np.asarray(lon), np.asarray(lat))
    cl = np.cos(lat)
    return np.stack([cl * np.sin(lon), cl * np.cos(lon), np.sin(lat)], axis=-1)


def direction_to_lonlat(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(..., 3) directions (need not be unit) -> lon, lat (...) in radians."""
    d = np.asarray(d)
    n = np.linalg.norm(d, axis=-1)
    lon = np.arctan2(d[..., 0], d[..., 1])
    lat = np.arcsin(np.clip(d[..., 2] / np.where(n > 0, n, 1.0), -1.0, 1.0))
    return lon, lat


def pixel_to_lonlat(u: np.ndarray, v: np.ndarray, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Continuous pixel coordinates (centre of pixel k at k + 0.5) -> lon, lat radians."""
    width = 2 * height
    lon = TWO_PI * (np.asarray(u) / width - 0.5)
    lat = math.pi * (0.5 - np.asarray(v) / height)
    return lon, lat


def lonlat_to_pixel(lon: np.ndarray, lat: np.ndarray, height: int) -> tuple[np.ndarray, np.ndarray]:
    """lon, lat radians -> continuous pixel coordinates (u in [0, W), wrapped; v in [0, H])."""
    width = 2 * height
    u = (np.asarray(lon) / TWO_PI + 0.5) * width
    u = np.mod(u, width)
    v = (0.5 - np.asarray(lat) / math.pi) * height
    return u, v


def pixel_to_direction(u: np.ndarray, v: np.ndarray, height: int) -> np.ndarray:
    """Continuous pixel coordinates -> (..., 3) unit world directions."""
    return lonlat_to_direction(*pixel_to_lonlat(u, v, height))


def direction_to_pixel(d: np.ndarray, height: int) -> tuple[np.ndarray, np.ndarray]:
    """(..., 3) world directions -> continuous pixel coordinates (u, v)."""
    return lonlat_to_pixel(*direction_to_lonlat(d), height)


def pixel_grid_lonlat(height: int, dtype: DTypeLike = np.float64) -> tuple[np.ndarray, np.ndarray]:
    """Per-column longitudes (W,) and per-row latitudes (H,) of the pixel centres."""
    width = 2 * height
    lon = TWO_PI * ((np.arange(width, dtype=dtype) + 0.5) / width - 0.5)
    lat = math.pi * (0.5 - (np.arange(height, dtype=dtype) + 0.5) / height)
    return lon, lat


def pixel_grid_directions(height: int, dtype: DTypeLike = np.float64) -> np.ndarray:
    """(H, W, 3) unit directions of every pixel centre of an H x 2H panorama."""
    lon, lat = pixel_grid_lonlat(height, dtype)
    return lonlat_to_direction(lon[None, :], lat[:, None]).astype(dtype, copy=False)


# --- torch -----------------------------------------------------------------------------


def lonlat_to_direction_torch(lon: torch.Tensor, lat: torch.Tensor) -> torch.Tensor:
    """(...) lon, lat tensors -> (..., 3) unit directions; differentiable."""
    lon, lat = torch.broadcast_tensors(lon, lat)
    cl = torch.cos(lat)
    return torch.stack([cl * torch.sin(lon), cl * torch.cos(lon), torch.sin(lat)], dim=-1)


def direction_to_lonlat_torch(d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(..., 3) directions -> lon, lat tensors (...); differentiable away from the poles."""
    n = torch.linalg.norm(d, dim=-1).clamp_min(1e-12)
    lon = torch.atan2(d[..., 0], d[..., 1])
    lat = torch.asin((d[..., 2] / n).clamp(-1.0, 1.0))
    return lon, lat


def pixel_to_direction_torch(u: torch.Tensor, v: torch.Tensor, height: int) -> torch.Tensor:
    """Continuous pixel coordinates (tensors) -> (..., 3) unit directions."""
    width = 2 * height
    lon = TWO_PI * (u / width - 0.5)
    lat = math.pi * (0.5 - v / height)
    return lonlat_to_direction_torch(lon, lat)


def direction_to_pixel_torch(d: torch.Tensor, height: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(..., 3) directions -> continuous pixel coordinates (u wrapped into [0, W), v)."""
    width = 2 * height
    lon, lat = direction_to_lonlat_torch(d)
    u = torch.remainder((lon / TWO_PI + 0.5) * width, width)
    v = (0.5 - lat / math.pi) * height
    return u, v
