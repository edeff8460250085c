"""Shading of the mesh renderers: albedo x (ambient + diffuse x Lambert).

    rgb = albedo * (ambient + diffuse * max(0, n . l))

n is the surface normal turned towards the viewer (so thin, one-sided sheets shade
the same from both sides) and l the unit direction from the surface to the light. The
default light is a *headlight*: l is the reverse of the viewing ray, so surfaces facing
the camera show exactly their albedo (ambient + diffuse = 1) and grazing ones darken to
the ambient share, which keeps the object's shape readable from any viewpoint without a
scene-dependent light rig. Colours are used as stored (no sRGB/linear conversion), so
an unlit render reproduces the material colours exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Light:
    """A directional light or a headlight.

    direction: world-frame vector pointing from the surface *towards* the light; None
    for a headlight (light at the camera). ambient, diffuse: weights of the two terms.
    """

    direction: tuple[float, float, float] | None = None
    ambient: float = 0.35
    diffuse: float = 0.65

    def __post_init__(self):
        if self.direction is not None and not np.linalg.norm(self.direction) > 0:
            raise ValueError(f"light direction must be a non-zero vector, got {self.direction}")
        if self.ambient < 0 or self.diffuse < 0:
            raise ValueError(f"light weights must be >= 0, got ambient={self.ambient}, diffuse={self.diffuse}")


HEADLIGHT = Light()
#: Albedo only: renders the material colours unchanged.
UNLIT = Light(ambient=1.0, diffuse=0.0)


def shade(albedo: np.ndarray, normals: np.ndarray, view_dirs: np.ndarray, light: Light) -> np.ndarray:
    """(N, 3) albedo, (N, 3) unit normals facing the viewer, (N, 3) unit viewing-ray
    directions (camera -> surface), world frame -> (N, 3) float32 shaded colour in [0, 1]."""
    if light.diffuse == 0.0:
        return np.clip(albedo * np.float32(light.ambient), 0.0, 1.0).astype(np.float32)
    if light.direction is None:
        cos = -np.einsum("ij,ij->i", normals, view_dirs)
    else:
        to_light = np.asarray(light.direction, dtype=np.float64)
        cos = normals @ (to_light / np.linalg.norm(to_light))
    factor = light.ambient + light.diffuse * np.maximum(cos, 0.0)
    return np.clip(albedo * factor[:, None], 0.0, 1.0).astype(np.float32)
