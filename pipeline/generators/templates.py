"""Template views of a library asset: silhouette and albedo renders at 12 yaws x 2
pitches, reduced to appearance descriptors (what the `library` generator compares a
crop against).

A template (yaw a, pitch p) is a reference-style camera in the asset local frame:
Pi_persp(theta = a, phi = p, alpha = fov) moved to -radius * d(a, p), looking at the
origin (conventions section 4). a = 0 looks at the asset's front from the -Y side,
a = 90 at its +X side. Pitches are downward because panoramas are taken at eye
height: a crop's latitude is -20 deg for an object 2 m away whose centre is 0.75 m
below the camera, -45 deg close up, ~0 for wall-mounted things.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass

import numpy as np
import trimesh

from pipeline.generators.appearance import COLOUR_GRID, GRID, describe
from pipeline.geometry.camera import PinholeCamera
from pipeline.render.lighting import UNLIT
from pipeline.render.raycast import RayCaster
from pipeline.render.reference import reference_cameras

#: Bumped whenever the content of a template changes for the same settings.
TEMPLATE_VERSION = 1


@dataclass(frozen=True)
class TemplateSettings:
    """How templates are rendered; their hash keys the on-disk cache."""

    yaws_deg: tuple[float, ...] = tuple(float(a) for a in range(0, 360, 30))
    pitches_deg: tuple[float, ...] = (-15.0, -40.0)
    resolution: int = 128
    supersample: int = 2
    radius: float = 2.6
    fov_deg: float = 40.0
    grid: int = GRID
    colour_grid: int = COLOUR_GRID

    def key(self) -> str:
        """Short hash of the settings and the template version."""
        text = json.dumps({"version": TEMPLATE_VERSION, **asdict(self)}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def views(self) -> list[tuple[float, float]]:
        """(yaw, pitch) of every template, pitch-major: T = len(pitches) * len(yaws)."""
        return [(a, p) for p in self.pitches_deg for a in self.yaws_deg]

    def cameras(self) -> list[PinholeCamera]:
        """The T template cameras (c2w in the asset local frame), in `views()` order."""
        return [
            cam
            for p in self.pitches_deg
            for cam in reference_cameras(
                self.resolution, azimuths_deg=self.yaws_deg, pitch_deg=p, fov_deg=self.fov_deg, radius=self.radius
            )
        ]


@dataclass(frozen=True)
class AssetTemplates:
    """T templates of one asset (arrays indexed like `TemplateSettings.views()`).

    silhouette, weight (T, G, G) float32; lab (T, Gc, Gc, 3) float32; cover (T, Gc, Gc)
    float32 (see `Appearance`); side (T,) float32: side of the descriptor's square in
    asset units at the silhouette's median depth (its size in the image plane there).
    """

    silhouette: np.ndarray
    lab: np.ndarray
    cover: np.ndarray
    side: np.ndarray

    def arrays(self) -> dict[str, np.ndarray]:
        return asdict(self)


def render_templates(mesh: trimesh.Trimesh, settings: TemplateSettings) -> AssetTemplates:
    """Ray-cast the asset (local frame) from every template camera and describe each view.

    Albedo (unlit) colours, because a crop's shading depends on a light we do not know;
    the comparison then discounts lightness (see `retrieval`).
    """
    cameras = settings.cameras()
    views = RayCaster(mesh).render_views(cameras, light=UNLIT, supersample=settings.supersample)
    sil, lab, cover, side = [], [], [], []
    for cam, v in zip(cameras, views):
        d = describe(v.alpha, v.albedo, grid=settings.grid, colour_grid=settings.colour_grid)
        hit = np.isfinite(v.depth)
        z = float(np.median(v.depth[hit])) if hit.any() else settings.radius
        sil.append(d.silhouette)
        lab.append(d.lab)
        cover.append(d.cover)
        side.append(d.side_px * z / cam.K[0, 0])
    return AssetTemplates(np.stack(sil), np.stack(lab), np.stack(cover), np.asarray(side, np.float32))
