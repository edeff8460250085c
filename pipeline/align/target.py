"""What an aligner compares a placed object with: one instance's observation.

`AlignTarget` holds, for one instance, a low-resolution pinhole view around its crop
(the crop's direction, a wider field of view so that a too-large object is seen to
overflow), its soft mask, the pixels where the silhouette may be compared (not on
other instances: those may hide the object), depth and colour there, the object's
surface points in the world (measured depth, or the depth prior's pseudo point
cloud), its contact points and the height of its bottom when the prior knows them,
and the size prior of its label. Everything is in the world frame of
docs/conventions.md (Z up, metres, camera at the origin).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from pipeline.errors import Pano3DError
from pipeline.geometry import backproject_pinhole, perspective_crops, ray_length_to_zdepth
from pipeline.geometry.camera import PinholeCamera
from pipeline.priors.floor import ObjectPrior
from pipeline.priors.sizes import SizeRange
from pipeline.render.soft import SoftPose, SurfaceSamples, soft_render
from pipeline.scene import CropView

#: The compare view sees this much more than the crop (a too-large object must overflow
#: the mask inside the image, not outside it).
WIDEN = 1.3
MAX_FOV_DEG = 140.0
#: Masks are cut at this multiple of the compare resolution, then area-averaged.
SUPERSAMPLE = 4
#: Surface points kept per object (random subset): cost grows with them, accuracy does not.
MAX_POINTS = 800
MIN_POINTS = 30
#: Surface layers an asset's samples stack over its silhouette (front, back, inside).
LAYERS = 3.0
#: Measured points this close to the floor mean the object stands on it (metres).
FLOOR_BAND = 0.1


@dataclass(frozen=True)
class AlignTarget:
    """One instance's observation at the compare resolution h x w.

    camera: compare camera (c2w world). mask (h, w): share of each pixel inside the
    instance mask. valid (h, w) 0/1: pixels where the silhouette is compared (0 on
    other instances). image (h, w, 3) colours in [0, 1]. depth (h, w) measured z-depth
    (m) at pixels fully inside the mask, 0 elsewhere, or None without measured depth.
    points (N, 3): world surface points (measured, or the prior's pseudo cloud when
    `measured` is False), or None. contacts (K, 3): world contact points or None.
    bottom_z: world z of the object's bottom (the floor, a support's top), or None.
    size_prior (3,): typical (w, d, h) metres of the label, or None.
    size_bounds: the label's size range (`pipeline.priors.sizes`), or None: the
    render-compare aligner keeps every side of the placed box within it.
    """

    name: str
    camera: PinholeCamera
    mask: torch.Tensor
    valid: torch.Tensor
    image: torch.Tensor
    depth: torch.Tensor | None
    points: torch.Tensor | None
    measured: bool
    contacts: torch.Tensor | None
    bottom_z: float | None
    size_prior: np.ndarray | None
    size_bounds: SizeRange | None = None

    @property
    def scale_m(self) -> float:
        """A length (m) of the object's size, for making geometric losses dimensionless:
        the RMS radius of its points, else the size prior's half diagonal."""
        if self.points is not None and len(self.points) >= MIN_POINTS:
            p = self.points
            return max(float(torch.sqrt(((p - p.mean(0)) ** 2).sum(1).mean())), 0.05)
        if self.size_prior is not None:
            return float(np.linalg.norm(self.size_prior)) / 2.0
        return 0.5

    @property
    def device(self) -> torch.device:
        """Where its tensors are (`build_target`'s device): the aligners render there."""
        return self.mask.device


def _area_downsample(img: np.ndarray, res: int) -> np.ndarray:
    return cv2.resize(img.astype(np.float32), (res, res), interpolation=cv2.INTER_AREA)


def front_depth(
    ray_hi: np.ndarray,
    own_hi: np.ndarray,
    cam_hi: PinholeCamera,
    res: int,
    mask: np.ndarray,
    samples: int,
    device: torch.device | str = "cpu",
) -> torch.Tensor:
    """(res, res) z-depth target of the compare view from the measured depth's crop by
    cam_hi (ray_hi, ray length, the view's supersampled size), rendered like the placed object is:
    the measured surface inside the mask splatted by the soft renderer, with kernels as
    wide as those of an asset drawn with `samples` samples (0 where the pixel is not
    fully inside the mask).

    The soft depth is a front envelope (a nearer surface wins up to ~2 kernel widths
    into a farther one: through the gaps of open shelves it shows the shelves' fronts,
    on slanted faces it is a little nearer than the surface); a target rendered the same
    way has the same envelope, so the two compare without bias. Rendered on `device`.
    """
    z = ray_length_to_zdepth(ray_hi, cam_hi)
    inside = own_hi & np.isfinite(z) & (z > 0)
    if not inside.any():
        return torch.zeros(res, res, device=device)
    rays = cam_hi.pixel_rays()[inside]
    pts_cam = rays * z[inside][:, None]
    world = pts_cam @ cam_hi.c2w[:3, :3].T + cam_hi.c2w[:3, 3]
    normals = -(rays / np.linalg.norm(rays, axis=1, keepdims=True)) @ cam_hi.c2w[:3, :3].T
    # An asset covers its silhouette about LAYERS times over with `samples` kernels.
    f = cam_hi.K[0, 0] * res / cam_hi.width
    a_px = LAYERS * float(mask.sum()) / samples
    areas = a_px * (z[inside] / f) ** 2
    splat = SurfaceSamples(
        *(
            torch.as_tensor(np.asarray(a), dtype=torch.float32, device=device)
            for a in (world, normals, np.zeros_like(world), areas)
        )
    )
    zero = torch.zeros(1, 3, device=device)
    with torch.no_grad():
        r = soft_render(splat, SoftPose(zero, zero.clone()), cam_hi.scaled(res), light=None)
    keep = torch.as_tensor(mask > 0.999, device=device) & (r.silhouette[0] > 0.5)
    return torch.where(keep, r.depth[0], torch.zeros((), device=device))


def measured_points(crop: CropView, seed: int, max_points: int = MAX_POINTS) -> np.ndarray | None:
    """(N, 3) world points of the crop depth inside the mask (random subset), or None
    when the crop has no depth."""
    if crop.depth is None:
        return None
    pts = backproject_pinhole(crop.depth, crop.camera)[crop.mask]
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) > max_points:
        pts = pts[np.random.default_rng(seed).choice(len(pts), max_points, replace=False)]
    return pts


def object_points(crop: CropView, prior: ObjectPrior | None, seed: int) -> tuple[np.ndarray | None, bool]:
    """The object's surface points and whether they are measured: the crop depth when
    there is depth, else the depth prior's pseudo cloud, else None."""
    pts = measured_points(crop, seed)
    if pts is not None and len(pts) >= MIN_POINTS:
        return pts, True
    if prior is not None and len(prior.points) > 0:
        return prior.points, False
    return None, False


def build_target(
    name: str,
    crop: CropView,
    pano_rgb: np.ndarray,
    own_mask: np.ndarray,
    others_mask: np.ndarray,
    depth: np.ndarray | None,
    prior: ObjectPrior | None,
    camera_height: float,
    size_prior: np.ndarray | None,
    res: int,
    seed: int,
    samples: int = 1024,
    size_bounds: SizeRange | None = None,
    device: torch.device | str = "cpu",
) -> AlignTarget:
    """The AlignTarget of one instance.

    crop: its CropView (direction, points). pano_rgb (H, 2H, 3) uint8; own_mask,
    others_mask (H, 2H) bool: this instance and the union of all the others. depth
    (H, 2H) measured ray length or None. prior: the depth prior's ObjectPrior or None.
    res: side of the compare view in pixels. samples: the asset's soft-render samples
    (the depth target is drawn with kernels of the same width). size_bounds: the
    label's size range, or None. device: where its tensors go (the aligners render there).
    """
    fov = min(crop.fov_deg * WIDEN, MAX_FOV_DEG)
    hi = res * SUPERSAMPLE
    pts, measured = object_points(crop, prior, seed)
    views = [(own_mask.astype(np.uint8), "nearest"), (others_mask.astype(np.uint8), "nearest"), (pano_rgb, "bilinear")]
    if depth is not None and measured:  # nearest: bilinear would blend foreground and background
        views.append((depth.astype(np.float32), "nearest"))
    (own, others, rgb, *ray_hi), cam_hi = perspective_crops(views, crop.lon_deg, crop.lat_deg, fov, hi)
    if not own.any():
        raise Pano3DError("the instance mask is not visible in its own crop; the mask is probably empty or broken")
    camera = cam_hi.scaled(res)
    mask = _area_downsample(own, res)
    # A pixel partly covered by another instance may hide part of the object: not compared.
    valid = (_area_downsample(others, res) < 1e-3).astype(np.float32)
    image = _area_downsample(rgb, res) / 255.0
    depth_lr = None
    if ray_hi:
        depth_lr = front_depth(ray_hi[0], own.astype(bool), cam_hi, res, mask, samples, device)
    contacts = None
    bottom_z = None
    if measured and pts is not None:  # measured points always exist
        if float(np.min(pts[:, 2])) < -camera_height + FLOOR_BAND:
            bottom_z = -float(camera_height)
    elif prior is not None:
        bottom_z = prior.bottom_z
        if len(prior.contacts):
            contacts = torch.as_tensor(prior.contacts, dtype=torch.float32, device=device)

    def tensor(a):
        return None if a is None else torch.as_tensor(np.asarray(a), dtype=torch.float32, device=device)

    return AlignTarget(
        name,
        camera,
        tensor(mask),
        tensor(valid),
        tensor(image),
        depth_lr,
        tensor(pts),
        measured,
        contacts,
        bottom_z,
        size_prior,
        size_bounds,
    )


def angular_size(target: AlignTarget) -> float:
    """Angular diameter (radians) of the mask in the compare view (its larger side)."""
    m = target.mask.cpu().numpy() > 0.5
    if not m.any():
        return 0.0
    rows, cols = np.nonzero(m)
    f = target.camera.K[0, 0]
    span = max(cols.max() - cols.min() + 1, rows.max() - rows.min() + 1)
    return 2.0 * math.atan(span / (2.0 * f))
