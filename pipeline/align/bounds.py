"""Hard size bounds of placements: every side of a placed box within its label's range.

A placement T = [R | t] diag(s) of a local-frame asset whose box has sides `extents`
(3,) has sides s * extents along its own axes. `pipeline.priors.sizes.SizeRange`
gives the bound of each side (the longer horizontal side gets the longer range);
`bound_transform` brings the sides into it and `bound_log_scale` does the same for the
optimiser's log scales.

Where a side shrinks, the face nearest to the camera (the world origin) stays where it
is: what the camera sees of an object is its near side, and a stretch along the view
ray (the unseen extent) is taken off the back. Vertically the bottom stays (an object
on the floor stays on it).
"""

from __future__ import annotations

import numpy as np
import torch

from pipeline.geometry.transforms import affine_from_rts, decompose_affine
from pipeline.priors.sizes import HARD_FACTOR, SizeRange

#: Local axes with an extent below this (the local box's largest side is 1) are left
#: unbounded: a plane-modelled rug has no thickness to scale.
FLAT = 1e-3


def bounded_sides(sides: np.ndarray, extents: np.ndarray, bounds: SizeRange) -> np.ndarray:
    """(3,) sides clipped into the label's bound (flat axes kept)."""
    lo, hi = bounds.bounds_for(sides)
    return np.where(np.asarray(extents) < FLAT, sides, np.clip(sides, lo, hi))


def bound_transform(T: np.ndarray, extents: np.ndarray, bounds: SizeRange | None) -> np.ndarray:
    """T (4, 4) with its scale brought into the bound (module docstring); T itself when
    bounds is None or it already fits."""
    if bounds is None:
        return np.asarray(T, dtype=np.float64)
    R, t, s = decompose_affine(T)
    sides = s * extents
    new = bounded_sides(sides, extents, bounds)
    if np.allclose(new, sides):
        return np.asarray(T, dtype=np.float64)
    # In the object's axes, keep the face nearest to the camera on each horizontal axis
    # (the centre when the camera is between the faces), the bottom on the vertical one.
    camera = R.T @ (-np.asarray(t))  # the camera in the box's (unscaled) axes
    half, new_half = sides / 2, new / 2
    shift = np.zeros(3)
    for k in range(2):
        if camera[k] < -half[k]:
            shift[k] = -half[k] + new_half[k]
        elif camera[k] > half[k]:
            shift[k] = half[k] - new_half[k]
    shift[2] = -half[2] + new_half[2]
    return affine_from_rts(R, t + R @ shift, np.where(np.asarray(extents) < FLAT, s, new / np.maximum(extents, FLAT)))


def bound_log_scale(log_scale: torch.Tensor, extents: np.ndarray, bounds: SizeRange) -> torch.Tensor:
    """(B, 3) log scales with every hypothesis' sides brought into the bound (flat axes
    kept); no gradient: a projection after an optimiser step."""
    ext = torch.as_tensor(np.maximum(extents, FLAT), dtype=log_scale.dtype, device=log_scale.device)
    sides = torch.exp(log_scale) * ext
    (major_lo, major_hi), (minor_lo, minor_hi) = bounds.horizontal()
    f = HARD_FACTOR
    x_major = sides[:, 0] >= sides[:, 1]

    def per_axis(major: float, minor: float, z: float) -> torch.Tensor:
        major_t, minor_t = torch.full_like(sides[:, 0], major), torch.full_like(sides[:, 0], minor)
        return torch.stack(
            [
                torch.where(x_major, major_t, minor_t),
                torch.where(x_major, minor_t, major_t),
                torch.full_like(sides[:, 2], z),
            ],
            dim=1,
        )

    lo = per_axis(major_lo / f, minor_lo / f, float(bounds.lo[2]) / f)
    hi = per_axis(major_hi * f, minor_hi * f, float(bounds.hi[2]) * f)
    bounded = torch.log(torch.minimum(torch.maximum(sides, lo), hi) / ext)
    flat = torch.as_tensor(np.asarray(extents) < FLAT, device=log_scale.device)
    return torch.where(flat[None, :], log_scale, bounded)
