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


@dataclass(frozen=True)
class Descriptors:
    """Stacked template descriptors, any leading shape (...):

    silhouette (..., G*G) float32; lab (..., Gc*Gc, 3) float32; cover (..., Gc*Gc)
    float32; side (...) float32: square side in asset units at the median depth;
    scale (...) metres per asset unit (the catalogue's largest typical side).
    """

    silhouette: np.ndarray
    lab: np.ndarray
    cover: np.ndarray
    side: np.ndarray
    scale: np.ndarray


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


def scores(d: Descriptors, query: Appearance, side_m: float | None = None) -> np.ndarray:
    """(...) scores of the descriptors against the crop's; side_m: the crop's square
    side in metres at its median depth (None without depth: no size term)."""
    q = query.silhouette.reshape(-1)
    w = query.weight.reshape(-1)
    inter = (np.minimum(d.silhouette, q) * w).sum(-1)
    union = (np.maximum(d.silhouette, q) * w).sum(-1)
    out = inter / np.maximum(union, 1e-6)
    out = out * colour_similarity(d.lab, d.cover, query.lab.reshape(-1, 3), query.cover.reshape(-1))
    if side_m is not None and side_m > 0:
        ratio = np.log(side_m / np.maximum(d.side * d.scale, 1e-9))
        out = out * (SIZE_FLOOR + (1.0 - SIZE_FLOOR) * np.exp(-0.5 * (ratio / SIZE_SIGMA) ** 2))
    return out


@dataclass(frozen=True)
class TemplateIndex:
    """The templates of N assets: ids (N,), yaws_deg (T,) of the views, descriptors with
    leading shape (N, T) (scale broadcast per asset)."""

    ids: tuple[str, ...]
    yaws_deg: np.ndarray
    descriptors: Descriptors

    @classmethod
    def build(cls, library: AssetLibrary, templates: dict[str, AssetTemplates],
              settings: TemplateSettings) -> "TemplateIndex":
        ids = tuple(templates)
        views = np.asarray(settings.views(), dtype=np.float64)
        n, t = len(ids), len(views)
        items = [templates[i] for i in ids]
        scale = np.asarray([max(library.entry(i).size) for i in ids], np.float32)
        d = Descriptors(np.stack([x.silhouette for x in items]).reshape(n, t, -1).astype(np.float32),
                        np.stack([x.lab for x in items]).reshape(n, t, -1, 3).astype(np.float32),
                        np.stack([x.cover for x in items]).reshape(n, t, -1).astype(np.float32),
                        np.stack([x.side for x in items]).astype(np.float32),
                        np.repeat(scale[:, None], t, axis=1))
        return cls(ids, views[:, 0], d)


@dataclass(frozen=True)
class Match:
    """One asset's best view: score in [0, 1]; yaw (deg, the HINT_YAW convention) of
    that view; side: its square side in asset units (gives the viewing distance)."""

    asset_id: str
    score: float
    yaw_deg: float
    side: float


def coarse_rank(index: TemplateIndex, query: Appearance, side_m: float | None = None) -> list[Match]:
    """Every asset's best template, best asset first."""
    s = scores(index.descriptors, query, side_m)
    best = s.argmax(axis=1)
    rows = np.arange(len(best))
    top = s[rows, best]
    side = index.descriptors.side[rows, best]
    order = np.argsort(-top, kind="stable")
    return [Match(index.ids[n], float(top[n]), float(index.yaws_deg[best[n]]), float(side[n])) for n in order]
