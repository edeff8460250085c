"""Depth backend `depth-anything`: metric panorama depth from a monocular model
(`transformers` `DepthAnythingForDepthEstimation`, e.g. Depth Anything V2 Metric
Indoor) run on perspective tiles that cover the sphere.

Each tile's prediction is z-depth (metres along its optical axis), turned into ray
length (`pipeline.geometry.zdepth_to_ray_length`) and pasted into the equirectangular
frame. Monocular models get each view's scale a little wrong, so the tiles are aligned
to each other: per tile a log-scale s_k, fitted by least squares so that on every
overlap of tiles j and k the median of log r_j + s_j - log r_k - s_k is zero, with the
scales' mean held at 0 (the model's metric scale, on average, is kept). The aligned
tiles are blended in log space with weights that fall to zero at each tile's border,
so there is no seam. Then the camera height is measured from the floor as for a given
depth (`pipeline.stages.depth.camera_height_of`).
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

from models.perception import loading, tiles
from models.perception.grounding import normalised
from pipeline.backends import DEPTH_ANYTHING
from pipeline.config import DepthConfig
from pipeline.geometry import PinholeCamera, paste_to_equirect, zdepth_to_ray_length

DEPTH_CLASS = "DepthAnythingForDepthEstimation"
#: Least overlap (panorama pixels) for a pair of tiles to constrain their relative scale.
MIN_OVERLAP = 32
#: Panorama height at which the scales are fitted (overlaps are large: a coarse grid
#: measures their medians as well, in a sixteenth of the memory of a 1024-row panorama).
FIT_HEIGHT = 256


@torch.no_grad()
def tile_zdepth(model, image: np.ndarray) -> np.ndarray:
    """(s, s) float32 z-depth (metres) of an (s, s, 3) uint8 tile; s a multiple of the model's patch."""
    dev = next(model.parameters()).device
    out = model(pixel_values=normalised(image).to(dev)).predicted_depth[0].float().cpu().numpy()
    side = image.shape[0]
    return out if out.shape == (side, side) else cv2.resize(out, (side, side), interpolation=cv2.INTER_LINEAR)


def _tent(side: int) -> np.ndarray:
    """(side, side) weights: 1 at the centre, falling linearly to 0 at the border."""
    t = 1.0 - np.abs((np.arange(side) + 0.5) / side * 2.0 - 1.0)
    return np.outer(t, t).astype(np.float32)


def pasted_tile(camera: PinholeCamera, zdepth: np.ndarray, height: int) -> tuple[np.ndarray, np.ndarray]:
    """A tile's log ray length (H, 2H) (NaN outside its footprint or where unknown) and
    its blending weight (H, 2H) (0 there)."""
    ray = zdepth_to_ray_length(zdepth, camera).astype(np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        log = np.where(np.isfinite(ray) & (ray > 0), np.log(ray), np.nan).astype(np.float32)
    pasted, inside = paste_to_equirect(log, camera, pano_height=height)
    w, _ = paste_to_equirect(_tent(camera.width), camera, pano_height=height)
    log_out = np.where(inside, pasted, np.nan).astype(np.float32)
    weight = np.where(inside & np.isfinite(log_out), w, 0.0).astype(np.float32)
    return log_out, weight


def fit_log_scales(logs: np.ndarray) -> np.ndarray:
    """(n,) log-scales that align the tiles' log ray lengths (n, H, 2H) on their overlaps
    (mean 0; a tile that overlaps none keeps 0)."""
    n = logs.shape[0]
    rows, rhs = [], []
    valid = np.isfinite(logs)
    for j in range(n):
        for k in range(j + 1, n):
            both = valid[j] & valid[k]
            count = int(both.sum())
            if count < MIN_OVERLAP:
                continue
            d = float(np.median(logs[j][both] - logs[k][both]))
            w = np.sqrt(count)
            row = np.zeros(n)
            row[j], row[k] = w, -w
            rows.append(row)
            rhs.append(-w * d)  # s_j - s_k = -(median of log r_j - log r_k)
    rows.append(np.full(n, np.sqrt(valid.sum() / n)))  # the mean stays 0, weighted like one overlap
    rhs.append(0.0)
    s, *_ = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)
    return s


def blend(cameras: list[PinholeCamera], zdepths: list[np.ndarray], scales: np.ndarray, height: int) -> np.ndarray:
    """(H, 2H) float32 ray length: the tiles' log ray lengths plus their log-scales,
    weighted mean (NaN where no tile sees), accumulated one tile at a time."""
    total = np.zeros((height, 2 * height), np.float32)
    acc = np.zeros_like(total)
    for camera, z, s in zip(cameras, zdepths, scales):
        log, w = pasted_tile(camera, z, height)
        acc += np.where(w > 0, (log + np.float32(s)) * w, 0.0)
        total += w
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total > 0, np.exp(acc / total), np.nan).astype(np.float32)


def estimate(
    rgb: np.ndarray, config: DepthConfig, check_cancel=lambda: None, *, on: torch.device | str = "cpu"
) -> np.ndarray:
    """(H, 2H) float32 metric ray length of an (H, 2H, 3) uint8 panorama (the model on device `on`)."""
    model = loading.load_model(DEPTH_ANYTHING, DEPTH_CLASS, on)
    cameras, zdepths = [], []
    for tile, image in tiles.make_tiles(rgb, config.tile_fov, config.tile_overlap, config.tile_size):
        check_cancel()
        cameras.append(tile.camera)
        zdepths.append(tile_zdepth(model, image))
    fit_height = min(rgb.shape[0], FIT_HEIGHT)
    logs = np.stack([pasted_tile(c, z, fit_height)[0] for c, z in zip(cameras, zdepths)])
    return blend(cameras, zdepths, fit_log_scales(logs), rgb.shape[0])


def run(state, ctx) -> dict:
    """Stage function: the panorama's depth from the model; the camera height from its floor."""
    from pipeline.stages.depth import camera_height_of

    depth = estimate(state.inputs.panorama.rgb, ctx.config.depth, ctx.check_cancel, on=ctx.device)
    out = {"depth": depth, "depth_source": "depth-anything"}
    height = camera_height_of(state, ctx, depth)
    if height is not None:
        out["camera_height"] = height
    return out


def check(folder, on: torch.device | str = "cpu") -> None:
    """Loads the depth model from `folder` on device `on` (``pano3d models``, a worker's
    warm-up; `pipeline.registry.ModelWeights.check`)."""
    import dataclasses

    loading.load_model(dataclasses.replace(DEPTH_ANYTHING, path=str(folder)), DEPTH_CLASS, on)
