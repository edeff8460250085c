"""The metric scale of registered views without any metric input, from their objects' sizes.

Registration gives the views' relative geometry up to one scale; without a known camera
height, a depth map or poses.json, that scale comes from the camera heights the depth
stages read off the images (`background.layout.camera_height_from_priors`: the measured
ceiling ratio combined with priors on the camera and the ceiling height). The placed
objects carry a second, independent reading of the same scale: a scene a factor s too
large holds objects a factor s larger than they are, and furniture comes in
standard sizes. Per placed object whose label has a size range
(`priors.sizes.size_range`), in log space:

    x = log(placed volume / typical volume) / 3,   sigma = mean over the axes of log(hi / lo) / 4

(the range read as +-2 sigma; at least MIN_OBJECT_SIGMA). Objects more than CLIP sigma
from the median are left out (a mirror sized by its frame, an object half hidden), and
the scale's correction c (log) is the posterior mean of a Gaussian with the heights'
reading as its prior,

    c = sum(x / sigma^2) / (1 / sigma_h^2 + sum(1 / sigma^2)),

where sigma_h is the heights' relative uncertainty from the same priors
(`heights_sigma`). Everything metric is then divided by exp(c) about the reference
camera: the objects, the views' positions, camera heights, layouts, background Gaussians
and room meshes (`scaled_run`, `scaled_object`); images seen from every camera are
unchanged by a uniform scaling about the reference camera, so nothing is re-fitted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from pipeline.scene import Background, Layout, ObjectResult

#: Least log-size uncertainty of one object (a label with a narrow range is still an
#: estimate: the placed size carries the alignment's error too).
MIN_OBJECT_SIGMA = 0.05
#: Objects farther than this many of their sigmas from the median ratio are left out.
CLIP = 3.0


@dataclass(frozen=True)
class ScaleEvidence:
    """What `object_scale` found: the factor every length is multiplied by, the
    objects' log size ratio (weighted mean) and their number, and the heights' sigma."""

    factor: float
    objects_log_ratio: float | None
    objects: int
    heights_sigma: float

    def as_dict(self) -> dict:
        return {
            "source": "camera heights (priors) + object sizes",
            "factor": round(self.factor, 5),
            "objects": self.objects,
            "objects_log_ratio": None if self.objects_log_ratio is None else round(self.objects_log_ratio, 5),
            "heights_sigma": round(self.heights_sigma, 5),
        }


def heights_sigma(layouts: list[Layout | None]) -> float:
    """Relative (log) uncertainty of the camera heights measured from priors in the
    views with these layouts, pooled as independent readings: per view the posterior
    sigma of `camera_height_from_priors` (the camera prior's alone without a ceiling)
    over the height."""
    from pipeline.background.layout import CAMERA_HEIGHT_PRIOR, camera_height_sigma_from_priors

    precision = 0.0
    for layout in layouts:
        h = layout.camera_height if layout is not None else CAMERA_HEIGHT_PRIOR[0]
        ceiling = layout.ceiling_height if layout is not None else None
        sigma = camera_height_sigma_from_priors(ceiling / h - 1.0 if ceiling else None)
        precision += (h / sigma) ** 2
    return 1.0 / math.sqrt(precision) if precision > 0 else CAMERA_HEIGHT_PRIOR[1] / CAMERA_HEIGHT_PRIOR[0]


def object_log_ratios(objects: list[ObjectResult]) -> tuple[np.ndarray, np.ndarray]:
    """(x (K,), sigma (K,)) of the placed objects whose labels have a size range (module
    docstring), before clipping."""
    from pipeline.geometry.boxes import oriented_box_of_mesh
    from pipeline.priors.sizes import size_range

    x, s = [], []
    for obj in objects:
        if obj.status != "placed" or obj.T is None or obj.asset is None or obj.asset.mesh is None:
            continue
        r = size_range(obj.label)
        if r is None:
            continue
        placed = np.asarray(oriented_box_of_mesh(obj.asset.mesh, obj.T).extents, dtype=np.float64)
        if np.any(placed <= 0):
            continue
        x.append(float(np.log(np.prod(placed) / np.prod(r.typical))) / 3.0)
        s.append(max(float(np.mean(np.log(r.hi / np.maximum(r.lo, 1e-3)))) / 4.0, MIN_OBJECT_SIGMA))
    return np.asarray(x, dtype=np.float64), np.asarray(s, dtype=np.float64)


def object_scale(objects: list[ObjectResult], sigma_h: float) -> ScaleEvidence:
    """The factor (module docstring) for objects placed in a scene whose scale the
    camera heights give with relative uncertainty `sigma_h`; 1 without sized objects."""
    x, s = object_log_ratios(objects)
    if len(x):
        keep = np.abs(x - np.median(x)) <= CLIP * s
        x, s = x[keep], s[keep]
    if not len(x):
        return ScaleEvidence(1.0, None, 0, sigma_h)
    w = 1.0 / s**2
    c = float(np.sum(w * x) / (1.0 / sigma_h**2 + np.sum(w)))
    return ScaleEvidence(math.exp(-c), float(np.sum(w * x) / np.sum(w)), int(len(x)), sigma_h)


def _scaling(f: float) -> np.ndarray:
    return np.diag([f, f, f, 1.0])


def scaled_object(obj: ObjectResult, f: float) -> ObjectResult:
    """The object with its placement scaled by f about the world origin, recorded as a
    "scale" step of its history (the earlier steps keep the scale they were made at)."""
    out = replace(obj, history=list(obj.history), warnings=list(obj.warnings))
    if obj.T is not None:
        out.place("scale", _scaling(f) @ obj.T, factor=f)
    return out


def scaled_layout(layout: Layout | None, f: float) -> Layout | None:
    if layout is None:
        return None
    return replace(
        layout,
        camera_height=layout.camera_height * f,
        ceiling_height=None if layout.ceiling_height is None else layout.ceiling_height * f,
        polygon=None if layout.polygon is None else np.asarray(layout.polygon) * f,
    )


def scaled_background(background: Background, f: float) -> Background:
    """A view's background (its own camera frame) scaled by f about its camera."""
    from pipeline.geometry.gaussians import transform_gaussians

    mesh = background.mesh
    if mesh is not None:
        mesh = mesh.copy()
        mesh.apply_scale(f)
    g = background.gaussians
    return replace(
        background,
        layout=scaled_layout(background.layout, f),
        gaussians=None if g is None else transform_gaussians(g, _scaling(f)),
        mesh=mesh,
    )
