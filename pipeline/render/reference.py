"""Reference renders of an asset in its local frame (conventions section 4; paper
supplementary: V = 4 views, 20 deg downward pitch, 518 x 518).

Camera a (azimuth a in 0/90/180/270 deg) is the crop camera Pi_persp(theta = a,
phi = -20 deg, alpha = 40 deg) moved to -r d(a, -20 deg), r = 2.6 asset units, so it
looks at the origin from above. Azimuth 0 sits on the -Y side, i.e. it sees the
asset's front. With the asset inside [-0.5, 0.5]^3 (bounding sphere 0.866) every view
contains the whole asset: asin(0.866 / 2.6) = 19.5 deg < alpha / 2.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.geometry.camera import PinholeCamera
from pipeline.geometry.equirect import lonlat_to_direction
from pipeline.render.lighting import HEADLIGHT, Light
from pipeline.render.meshscene import Geometry
from pipeline.render.raycast import RayCaster

AZIMUTHS_DEG = (0.0, 90.0, 180.0, 270.0)
PITCH_DEG = -20.0
FOV_DEG = 40.0
RADIUS = 2.6
RESOLUTION = 518


def reference_cameras(
    resolution: int = RESOLUTION,
    *,
    azimuths_deg: Sequence[float] = AZIMUTHS_DEG,
    pitch_deg: float = PITCH_DEG,
    fov_deg: float = FOV_DEG,
    radius: float = RADIUS,
) -> list[PinholeCamera]:
    """The V reference cameras, c2w in the asset local frame, resolution x resolution
    pixels (intrinsics from the field of view, so any resolution sees the same view)."""
    if resolution < 1:
        raise ValueError(f"reference render resolution must be >= 1 pixel, got {resolution}")
    cameras = []
    for a in azimuths_deg:
        d = lonlat_to_direction(math.radians(a), math.radians(pitch_deg))
        cameras.append(PinholeCamera.look(a, pitch_deg, fov_deg, resolution, resolution, position=-radius * d))
    return cameras


@dataclass(frozen=True)
class ReferenceViews:
    """V renders of one asset.

    images (V, S, S, 3) float32 rgb over the background; masks (V, S, S) float32
    coverage (binary unless supersampled); depths (V, S, S) float32 z-depth in asset
    units, inf off the asset; cameras: the V PinholeCameras (c2w in the local frame).
    """

    images: np.ndarray
    masks: np.ndarray
    depths: np.ndarray
    cameras: tuple[PinholeCamera, ...]


def render_reference_views(
    asset: Geometry,
    resolution: int = RESOLUTION,
    *,
    light: Light = HEADLIGHT,
    supersample: int = 1,
    background=(0.0, 0.0, 0.0),
    cameras: Sequence[PinholeCamera] | None = None,
) -> ReferenceViews:
    """Ray-cast an asset (mesh or scene in the local frame) from the reference cameras
    (`reference_cameras(resolution)` unless given) with one BVH and one ray batch."""
    cameras = reference_cameras(resolution) if cameras is None else list(cameras)
    views = RayCaster(asset).render_views(cameras, light=light, supersample=supersample, background=background)
    return ReferenceViews(
        images=np.stack([v.rgb for v in views]),
        masks=np.stack([v.alpha for v in views]),
        depths=np.stack([v.depth for v in views]),
        cameras=tuple(cameras),
    )
