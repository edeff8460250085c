"""Verification of a shortlisted asset: render it the way the crop saw it and score again.

The cached templates look from 2.6 asset units at two fixed pitches; a crop sees its
object from its own distance (often closer, so with stronger perspective) and
latitude. For each shortlisted asset this renders a few views around the best
template's yaw from the crop's latitude and from the distance at which the asset
would subtend the crop's angular size, and scores them like templates (and, for an
occluded instance, like `occlusion` says). With crop depth a view's score is also
multiplied by `retrieval.relief_similarity` of its depth relief against the crop's
(what the unlit templates cannot see: a sink's basin, shelves' depth, a front's
recesses), and views around the opposite yaw are tried as well, since a box's outline
is the same from behind. That costs a few milliseconds per asset, so the shortlist
stays short.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from pipeline.generators import retrieval
from pipeline.generators.appearance import describe, relief
from pipeline.generators.occlusion import occluded_score
from pipeline.generators.query import Query
from pipeline.generators.retrieval import Descriptors, Match, relief_similarity, scores, shape_cues_similarity
from pipeline.geometry.camera import PinholeCamera
from pipeline.render.lighting import UNLIT
from pipeline.render.raycast import RayCaster
from pipeline.render.reference import reference_cameras

#: Yaw offsets (deg) around the best template's yaw: the templates are 30 deg apart.
YAW_OFFSETS = (-20.0, -10.0, 0.0, 10.0, 20.0)
#: ... and around the opposite yaw: a box-like asset's silhouette is the same from
#: behind, and its colours nearly so, but its depth relief is not.
FLIP_OFFSETS = (-10.0, 0.0, 10.0)
RESOLUTION = 80
#: Half the diagonal of the local frame's unit cube: nearer cameras would be inside.
_BOUNDING_RADIUS = math.sqrt(3.0) / 2.0


def crop_distance(match: Match, query: Query) -> float:
    """Distance (asset units) at which the asset's view subtends the crop's angular size."""
    return max(match.side * query.focal_px / query.appearance.side_px, 1.05 * _BOUNDING_RADIUS)


def verification_cameras(
    yaws_deg: Sequence[float], pitch_deg: float, distance: float, resolution: int = RESOLUTION
) -> list[PinholeCamera]:
    """Cameras looking at the local origin from `distance` at the given azimuths and
    pitch (reference-camera convention), with a field of view that holds the asset."""
    fov = 2.0 * math.degrees(math.asin(min(_BOUNDING_RADIUS / distance, 0.99)))
    return reference_cameras(
        resolution,
        azimuths_deg=yaws_deg,
        pitch_deg=float(np.clip(pitch_deg, -85.0, 85.0)),
        fov_deg=min(fov * 1.05, 150.0),
        radius=distance,
    )  # 5 % margin to the border


def verify(caster: RayCaster, match: Match, terms: tuple[float, float, float], query: Query, pitch_deg: float) -> Match:
    """The asset's best view from the crop's viewpoint (score and yaw replace the template's);
    terms: its (scale, support, height) from the catalogue (`retrieval.asset_terms`)."""
    scale, support, height = terms
    yaws = [match.yaw_deg + d for d in YAW_OFFSETS]
    if query.relief is not None and retrieval.RELIEF_SCALE > 0:
        yaws += [match.yaw_deg + 180.0 + d for d in FLIP_OFFSETS]
    cameras = verification_cameras(yaws, pitch_deg, crop_distance(match, query), RESOLUTION)
    best = Match(match.asset_id, 0.0, match.yaw_deg, match.side)
    for yaw, cam, view in zip(yaws, cameras, caster.render_views(cameras, light=UNLIT)):
        if not view.mask.any():
            continue
        d = describe(
            view.alpha,
            view.albedo,
            grid=query.appearance.silhouette.shape[0],
            colour_grid=query.appearance.cover.shape[0],
        )
        side = d.side_px * float(np.median(view.depth[view.mask])) / cam.K[0, 0]
        desc = Descriptors(
            d.silhouette.reshape(-1),
            d.lab.reshape(-1, 3),
            d.cover.reshape(-1),
            np.asarray(side, np.float32),
            np.asarray(scale, np.float32),
            np.asarray(support, np.float32),
            np.asarray(height, np.float32),
        )
        s = float(scores(desc, query.appearance, query.cues))
        rel = rel_cover = None
        if query.relief is not None and query.relief_cover is not None and retrieval.RELIEF_SCALE > 0:
            rel, rel_cover = relief(view.depth, view.mask, d.square, side, query.relief.shape[0])
            s *= relief_similarity(rel, rel_cover, query.relief, query.relief_cover)
        if query.occluded:
            occluded = occluded_score(query, d.silhouette, d.lab, d.cover, side, scale, rel, rel_cover) or 0.0
            s = max(s, occluded * float(shape_cues_similarity(desc, query.cues)))
        if s > best.score:
            best = Match(match.asset_id, s, yaw % 360.0, side)
    return best
