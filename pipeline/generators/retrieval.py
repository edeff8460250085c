"""Appearance scores of library templates against an instance crop.

A template's score is the product of three terms, each in [0, 1]:

- silhouette IoU of the bounding-box-aligned coverage maps, leaving out the cells an
  occluder hides;
- colour similarity exp(-dE / COLOUR_SCALE), dE the mean Lab distance over the cells
  both silhouettes cover, with lightness weighted by LIGHTNESS_WEIGHT because shading
  darkens a crop but not the albedo templates;
- when the crop has depth, size agreement SIZE_FLOOR + (1 - SIZE_FLOOR) exp(-log(r)^2 /
  (2 SIZE_SIGMA^2)), r the ratio of the crop's metric extent to the asset's at its
  catalogue size. SIZE_SIGMA = 0.3 allows real furniture's spread around a catalogue
  size; the floor keeps a well-matching shape of another size ahead of a poor shape of
  the right size, which is what a library without the exact object should return.

- when the query knows its elevation (`query.Query`), placement agreement with the
  asset's catalogue placement, from p, the chance that the visible bottom stands on
  the floor (1 below ON_FLOOR_M, 0 above OFF_FLOOR_M, linear between): a wall-mounted
  or ceiling asset gets 1 - (1 - MOUNTED_FLOOR) p, since an object whose bottom is on
  the floor is not hanging; a floor or against-wall asset 1 - (1 - RAISED_FLOOR)(1 - p),
  milder, because a bottom hidden by something barely in front, or a stand, also
  raises it; an on-top-of asset 1, since it stands on furniture or on the floor;
- when the query also knows its visible height, height agreement HEIGHT_FLOOR +
  (1 - HEIGHT_FLOOR) exp(-log(r)^2 / (2 HEIGHT_SIGMA^2)), r the ratio of that height
  to the asset's once the asset is scaled to the crop's square: its proportions in
  metres, which the silhouette confuses with perspective (a rug seen from above has a
  sofa's outline) and which hold for an asset of another size (unlike the size term).

An asset's score is its best template's. Verification (`verify`) adds a fourth term
from crop depth, `relief_similarity`, which needs a render at the crop's pose and so is
not part of the cached templates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.assets import AssetLibrary
from pipeline.generators.appearance import Appearance
from pipeline.generators.templates import AssetTemplates, TemplateSettings

COLOUR_SCALE = 20.0
LIGHTNESS_WEIGHT = 0.3
SIZE_SIGMA = 0.3
SIZE_FLOOR = 0.2
#: Mean relief difference (in units of the object's size) that costs a factor e.
RELIEF_SCALE = 0.1
#: Lowest relief factor: depth is a cue, not a veto (estimated depth is smoother).
RELIEF_FLOOR = 0.3
#: Relief difference that costs nothing: what resampling, the 10-deg yaw steps and
#: perspective leave between the right asset's render and its crop.
RELIEF_TOLERANCE = 0.02
MOUNTED_FLOOR = 0.3
RAISED_FLOOR = 0.6
#: Visible bottoms (metres above the floor) surely on the floor, and surely off it.
ON_FLOOR_M = 0.1
OFF_FLOOR_M = 0.3
HEIGHT_SIGMA = 0.25
HEIGHT_FLOOR = 0.3
#: Catalogue placement -> Descriptors.support code: +1 never on the floor, -1 on it, 0 either.
SUPPORT = {"wall-mounted": 1.0, "ceiling": 1.0, "floor": -1.0, "against-wall": -1.0, "on-top-of": 0.0}


@dataclass(frozen=True)
class Descriptors:
    """Stacked template descriptors, any leading shape (...):

    silhouette (..., G*G) float32; lab (..., Gc*Gc, 3) float32; cover (..., Gc*Gc)
    float32; side (...) float32: square side in asset units at the median depth;
    scale (...) metres per asset unit (the catalogue's largest typical side);
    support (...) the asset's placement code (SUPPORT: +1 hangs, -1 stands on the floor,
    0 either);
    height (...) the asset's height in asset units (catalogue height over largest side).
    """

    silhouette: np.ndarray
    lab: np.ndarray
    cover: np.ndarray
    side: np.ndarray
    scale: np.ndarray
    support: np.ndarray
    height: np.ndarray


def colour_similarity(lab: np.ndarray, cover: np.ndarray, query_lab: np.ndarray, query_cover: np.ndarray) -> np.ndarray:
    """exp(-dE / COLOUR_SCALE) of (..., Gc*Gc, 3) Lab maps with (..., Gc*Gc) coverage
    against the query's (Gc*Gc, 3) and (Gc*Gc,), dE averaged over the shared coverage."""
    overlap = np.minimum(cover, query_cover)
    diff = lab - query_lab
    diff[..., 0] *= LIGHTNESS_WEIGHT
    dist = np.sqrt((diff * diff).sum(-1))
    mean_de = (overlap * dist).sum(-1) / np.maximum(overlap.sum(-1), 1e-6)
    return np.exp(-mean_de / COLOUR_SCALE)


def relief_similarity(rel: np.ndarray, cover: np.ndarray, query_rel: np.ndarray, query_cover: np.ndarray) -> float:
    """RELIEF_FLOOR + (1 - RELIEF_FLOOR) exp(-max(d - RELIEF_TOLERANCE, 0) / RELIEF_SCALE),
    d the mean absolute difference of two (G, G) relief maps (`appearance.relief`) over
    the cells both cover by more than half, after removing their mean offset (an
    occluded or partly seen object's median is not its centre's); 1 when they share
    less than one cell."""
    w = np.minimum(cover, query_cover)
    w = np.where(w > 0.5, w, 0.0)
    total = float(w.sum())
    if total < 1.0:
        return 1.0
    diff = rel - query_rel
    diff = diff - float((w * diff).sum()) / total
    d = float((w * np.abs(diff)).sum()) / total
    return float(RELIEF_FLOOR + (1.0 - RELIEF_FLOOR) * np.exp(-max(d - RELIEF_TOLERANCE, 0.0) / RELIEF_SCALE))


@dataclass(frozen=True)
class MetricCues:
    """What crop depth says of the object, in metres (None: unknown): side_m, the side
    of the descriptor's square at the median depth; elevation_m, the visible bottom
    above the floor; height_m, the visible vertical extent (`query.Query`)."""

    side_m: float | None = None
    elevation_m: float | None = None
    height_m: float | None = None


NO_CUES = MetricCues()


def placement_similarity(support: np.ndarray | float, elevation_m: float | None) -> np.ndarray | float:
    """The placement factor (module docstring) of assets with `support` codes (SUPPORT)
    for a visible bottom `elevation_m` metres above the floor; 1 when that is unknown."""
    support = np.asarray(support, np.float32)
    if elevation_m is None:
        return np.ones_like(support)
    p = float(np.clip((OFF_FLOOR_M - elevation_m) / (OFF_FLOOR_M - ON_FLOOR_M), 0.0, 1.0))
    hangs = 1.0 - (1.0 - MOUNTED_FLOOR) * p
    stands = 1.0 - (1.0 - RAISED_FLOOR) * (1.0 - p)
    return np.where(support > 0, hangs, np.where(support < 0, stands, 1.0)).astype(np.float32)


def _gaussian_ratio(ratio: np.ndarray, sigma: float, floor: float) -> np.ndarray:
    return floor + (1.0 - floor) * np.exp(-0.5 * (np.log(ratio) / sigma) ** 2)


def shape_cues_similarity(d: Descriptors, cues: MetricCues) -> np.ndarray:
    """(...) product of the placement and height factors (module docstring) of the
    descriptors: the metric cues that hold however the view is framed."""
    out = np.ones_like(d.side)
    if cues.elevation_m is not None:
        out = out * placement_similarity(d.support, cues.elevation_m)
    if cues.height_m is not None and cues.side_m is not None and cues.side_m > 0:
        predicted = d.height * cues.side_m / np.maximum(d.side, 1e-9)
        out = out * _gaussian_ratio(cues.height_m / np.maximum(predicted, 1e-9), HEIGHT_SIGMA, HEIGHT_FLOOR)
    return out


def scores(d: Descriptors, query: Appearance, cues: MetricCues = NO_CUES) -> np.ndarray:
    """(...) scores of the descriptors against the crop's appearance and metric cues
    (without depth, NO_CUES: appearance alone)."""
    q = query.silhouette.reshape(-1)
    w = query.weight.reshape(-1)
    inter = (np.minimum(d.silhouette, q) * w).sum(-1)
    union = (np.maximum(d.silhouette, q) * w).sum(-1)
    out = inter / np.maximum(union, 1e-6)
    out = out * colour_similarity(d.lab, d.cover, query.lab.reshape(-1, 3), query.cover.reshape(-1))
    if cues.side_m is not None and cues.side_m > 0:
        out = out * _gaussian_ratio(cues.side_m / np.maximum(d.side * d.scale, 1e-9), SIZE_SIGMA, SIZE_FLOOR)
    return out * shape_cues_similarity(d, cues)


@dataclass(frozen=True)
class TemplateIndex:
    """The templates of N assets: ids (N,), yaws_deg (T,) of the views, descriptors with
    leading shape (N, T) (scale broadcast per asset)."""

    ids: tuple[str, ...]
    yaws_deg: np.ndarray
    descriptors: Descriptors

    @classmethod
    def build(
        cls, library: AssetLibrary, templates: dict[str, AssetTemplates], settings: TemplateSettings
    ) -> TemplateIndex:
        ids = tuple(templates)
        views = np.asarray(settings.views(), dtype=np.float64)
        n, t = len(ids), len(views)
        items = [templates[i] for i in ids]
        scale, support, height = np.asarray([asset_terms(library, i) for i in ids], np.float32).reshape(n, 3).T
        d = Descriptors(
            np.stack([x.silhouette for x in items]).reshape(n, t, -1).astype(np.float32),
            np.stack([x.lab for x in items]).reshape(n, t, -1, 3).astype(np.float32),
            np.stack([x.cover for x in items]).reshape(n, t, -1).astype(np.float32),
            np.stack([x.side for x in items]).astype(np.float32),
            np.repeat(scale[:, None], t, axis=1),
            np.repeat(support[:, None], t, axis=1),
            np.repeat(height[:, None], t, axis=1),
        )
        return cls(ids, views[:, 0], d)


@dataclass(frozen=True)
class Match:
    """One asset's best view: score in [0, 1]; yaw (deg, the HINT_YAW convention) of
    that view; side: its square side in asset units (gives the viewing distance)."""

    asset_id: str
    score: float
    yaw_deg: float
    side: float


def asset_terms(library: AssetLibrary, asset_id: str) -> tuple[float, float, float]:
    """The catalogue's part of an asset's Descriptors: (scale, support, height)."""
    entry = library.entry(asset_id)
    scale = max(entry.size)
    return scale, SUPPORT[entry.placement], entry.size[2] / scale


def coarse_rank(index: TemplateIndex, query: Appearance, cues: MetricCues = NO_CUES) -> list[Match]:
    """Every asset's best template, best asset first."""
    s = scores(index.descriptors, query, cues)
    best = s.argmax(axis=1)
    rows = np.arange(len(best))
    top = s[rows, best]
    side = index.descriptors.side[rows, best]
    order = np.argsort(-top, kind="stable")
    return [Match(index.ids[n], float(top[n]), float(index.yaws_deg[best[n]]), float(side[n])) for n in order]
