"""The generator interface (paper section 3.2.1: any image-to-3D generator plugs in).

A generator turns one instance's crops into candidate assets, best first:

    generator.generate(view: CropView, label: str | None, seed: int) -> list[Asset]

Every candidate's mesh (or Gaussians) is in the asset local frame of conventions
section 4: +Z up, centred on its bounding-box centre, largest side 1, front -Y when
the generator knows a front. `Asset.score` is in [0, 1], higher is better; `label` is
None when the instance's label is unknown; `seed` makes stochastic generators
reproducible (deterministic ones ignore it). A generator raises Pano3DError when it
cannot produce anything for this instance; the stage then fails that object alone.

Optional hints (`Asset.hints`, keys below) help the aligner but are never required.
"""

from __future__ import annotations

import math
from typing import Protocol

from pipeline.scene import Asset, CropView

#: float, degrees: the local-frame azimuth a from which the crop sees the asset, in the
#: reference-camera convention (a = 0 looks at the front from -Y, a = 90 at the +X side).
HINT_YAW = "yaw_deg"
#: (w, d, h) metres along the local X, Y, Z axes: the typical metric size (a prior).
HINT_SIZE = "size"
#: 4x4 local -> world, when the generator knows where the object is (depth-lift).
HINT_T = "T"
#: str: the library asset id of a retrieved asset.
HINT_ASSET_ID = "asset_id"


class Generator(Protocol):
    """What the generate stage calls for every instance."""

    name: str

    def generate(self, view: CropView, label: str | None, seed: int) -> list[Asset]: ...


def object_yaw(view: CropView, yaw_deg: float) -> float:
    """World yaw (radians, about +Z) of an upright object whose local frame the crop
    camera sees from azimuth `yaw_deg` (the HINT_YAW convention).

    The crop looks along world longitude lon; the same ray in the local frame has
    longitude a; a yaw psi turns local longitude a into world longitude a - psi, so
    psi = a - lon.
    """
    return math.radians(yaw_deg - view.lon_deg)
