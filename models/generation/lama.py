"""`background.inpaint=lama`: Big-LaMa (Suvorov et al. 2022) filling the objects' holes.

The weights are a folder (`pipeline.backends.BIG_LAMA`, `big-lama/`) holding either
- `big-lama.pt`, the TorchScript module the LaMa wrappers ship: ``model(image, mask)``
  with image (1, 3, h, w) float RGB in [0, 1], mask (1, 1, h, w) with 1 where to fill,
  both sides multiples of 8; it returns (1, 3, h, w) in [0, 1]; or
- `models/best.ckpt`, the official PyTorch Lightning checkpoint (the `big-lama.zip` of the
  LaMa repository), whose generator `lama_ffc` builds from the folder's `config.yaml`
  (Big-LaMa's settings without one) and loads strictly, behind the same call.
TorchScript wins when both are there. Models are cached per (file, modification time,
device), on the job's `device` setting (`pipeline.device`).

The panorama is filled at the working height on a copy padded as a sphere
(`pipeline.background.inpaint.sphere_pad`): columns wrap across the seam and the rows
beyond each pole continue over it (half a turn round), so a hole on the seam is filled
from the pixels that really surround it and the fill's first and last columns agree.
Near the poles the equirectangular image is stretched beyond what LaMa was trained on
(a cap is one point smeared over a whole row), so a hole reaching above POLE_CAP_DEG of
latitude is filled again on a perspective tile looking straight up (down) that covers
the cap and its surroundings (`pipeline.geometry.perspective_crop`; the tile's hole is
the panorama's already dilated hole, grown by one tile pixel for the resampling) and
pasted back with a feathered blend: weight 0 at POLE_CAP_DEG rising to 1 POLE_FEATHER_DEG
higher. The weight depends on latitude only and the tile on direction only, so the seam
stays continuous. The fill is then blended into the full-resolution panorama inside the
hole only (`blend`), like the classical inpainters.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from models.cache import ModelCache, torch_device
from pipeline.backends import BIG_LAMA
from pipeline.background.inpaint import WRAP_PAD, blend, resize, sphere_pad
from pipeline.device import resolve_device
from pipeline.errors import Pano3DError
from pipeline.geometry import paste_to_equirect, perspective_crop
from pipeline.registry import ModelWeights, weight_path

#: LaMa's downsampling needs sides that are multiples of this.
MULTIPLE = 8
#: Rows continued over each pole, as a share of the working height.
POLE_PAD = 0.125
#: Latitude (degrees) above which a hole is filled again on a pole tile.
POLE_CAP_DEG = 60.0
#: Latitudes over which the pole tile's fill fades in above POLE_CAP_DEG.
POLE_FEATHER_DEG = 10.0
#: Angular radius (degrees) a pole tile covers round its pole: the cap and context below it.
POLE_TILE_RADIUS_DEG = 45.0
#: The TorchScript file and the Lightning checkpoint, relative to the folder.
TORCHSCRIPT, CHECKPOINT, CONFIG = BIG_LAMA.files[0], BIG_LAMA.files[1], "config.yaml"

_cache = ModelCache()


def _read(path: Path, on: Any, fetch: str) -> Any:
    import torch

    if path.name == Path(TORCHSCRIPT).name:
        try:
            return torch.jit.load(str(path), map_location=on)
        except Exception as exc:  # not TorchScript (a state dict, a truncated file): the user must replace it
            raise Pano3DError(
                f"{path} does not load as a TorchScript LaMa ({type(exc).__name__}: {exc}); "
                f"replace it ({fetch}) or remove it to use {CHECKPOINT}"
            ) from None
    from models.generation.lama_ffc import LamaConfig, load_checkpoint

    config_file = path.parent.parent / CONFIG
    config = LamaConfig.from_yaml(config_file) if config_file.is_file() else LamaConfig()
    return load_checkpoint(path, config, on)


def load(weights: ModelWeights, on: Any) -> Any:
    """The LaMa module in `weights`' folder (module docstring), in eval mode on torch
    device `on` (a torch.device or its name); cached per (file, modification time, device)."""
    folder = weight_path(weights)
    fetch = f"fetch it on a machine with internet: `{weights.fetch_command()}`"
    found = [folder / f for f in weights.files if (folder / f).is_file()]
    if not found:
        raise Pano3DError(
            f"no Big-LaMa checkpoint in {folder} (neither {' nor '.join(weights.files)}; {weights.source}); {fetch}"
        )
    path, on = found[0], torch_device(on)
    key = (str(path.resolve()), path.stat().st_mtime, str(on))
    return _cache.get_or_load(key, lambda: _read(path, on, fetch).eval())


def check(folder: Path, on: str = "cpu") -> None:
    """``pano3d models``' check (and a worker's warm-up): the folder's model loads on
    device `on` into the cache and fills a 64 x 128 hole to the right shape."""
    import torch

    module = load(dataclasses.replace(BIG_LAMA, path=str(folder.resolve())), on)
    image, mask = torch.zeros(1, 3, 64, 128, device=on), torch.ones(1, 1, 64, 128, device=on)
    with torch.inference_mode():
        out = module(image, mask)
    if tuple(out.shape) != (1, 3, 64, 128):
        raise Pano3DError(f"{folder}'s model maps a (1, 3, 64, 128) image to {tuple(out.shape)}, not a LaMa fill")


def _round_up(n: int) -> int:
    return -(-n // MULTIPLE) * MULTIPLE


def _run(module: Any, image: np.ndarray, hole: np.ndarray) -> np.ndarray:
    """(h, w, 3) float in [0, 1]: `module` on an (h, w, 3) uint8 image and (h, w) bool hole."""
    import torch

    on = next(iter(module.parameters()), torch.zeros(0)).device
    x = torch.from_numpy(np.ascontiguousarray(image)).to(on).permute(2, 0, 1)[None].float() / 255.0
    m = torch.from_numpy(np.ascontiguousarray(hole)).to(on)[None, None].float()
    with torch.inference_mode():
        out: np.ndarray = module(x, m)[0].permute(1, 2, 0).clamp(0, 1).cpu().numpy()
    return out


def fill_equirect(module: Any, rgb: np.ndarray, hole: np.ndarray) -> np.ndarray:
    """(h, 2h, 3) float in [0, 1]: `module`'s fill of the (h, 2h) bool `hole` of an
    (h, 2h, 3) uint8 panorama, run on its sphere padding and cropped back."""
    h, w = hole.shape
    side, pole = max(1, int(w * WRAP_PAD)), max(1, int(h * POLE_PAD))
    # The extra rows and columns that make the sides multiples of 8 go to the bottom and right.
    bottom = pole + _round_up(h + 2 * pole) - (h + 2 * pole)
    right = side + _round_up(w + 2 * side) - (w + 2 * side)
    out = _run(module, sphere_pad(rgb, pole, bottom, side, right), sphere_pad(hole, pole, bottom, side, right))
    return out[pole : pole + h, side : side + w]


def pole_tile_size(h: int) -> int:
    """Side of a pole tile for a panorama h rows high: the panorama's resolution at the
    tile's centre (focal length h / pi pixels per radian), rounded up to a multiple of 8."""
    half = math.tan(math.radians(POLE_TILE_RADIUS_DEG))
    return _round_up(int(math.ceil(2 * half * h / math.pi)))


def fill_pole(module: Any, rgb: np.ndarray, hole: np.ndarray, north: bool) -> tuple[np.ndarray, np.ndarray]:
    """`module`'s fill on the tile looking straight at one pole, pasted back: the
    (h, 2h, 3) float fill in [0, 1] and its (h, 2h) blend weight (module docstring)."""
    h = hole.shape[0]
    size, lat = pole_tile_size(h), 90.0 if north else -90.0
    fov = 2 * POLE_TILE_RADIUS_DEG
    image, camera = perspective_crop(rgb, 0.0, lat, fov, size)
    tile_hole, _ = perspective_crop(hole, 0.0, lat, fov, size, interp="nearest")
    tile_hole = cv2.dilate(tile_hole.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    pasted, footprint = paste_to_equirect(_run(module, image, tile_hole).astype(np.float32), camera, pano_height=h)
    latitude = 90.0 - (np.arange(h) + 0.5) * 180.0 / h
    ramp = np.clip(((latitude if north else -latitude) - POLE_CAP_DEG) / POLE_FEATHER_DEG, 0.0, 1.0)
    return pasted, np.where(footprint, ramp[:, None], 0.0)


def fill(module: Any, rgb: np.ndarray, hole: np.ndarray) -> np.ndarray:
    """(h, 2h, 3) uint8: `module`'s fill of the (h, 2h) bool `hole` of an (h, 2h, 3)
    uint8 panorama: the equirectangular pass, with each pole cap the hole reaches filled
    again on its tile (module docstring)."""
    out = fill_equirect(module, rgb, hole)
    h = hole.shape[0]
    cap = int(math.floor((90.0 - POLE_CAP_DEG) / 180.0 * h))
    for north, rows in ((True, slice(0, cap)), (False, slice(h - cap, h))):
        if cap and hole[rows].any():
            pasted, weight = fill_pole(module, rgb, hole, north)
            out = weight[..., None] * pasted + (1.0 - weight[..., None]) * out
    return np.round(out * 255.0).astype(np.uint8)


def inpaint_lama(
    rgb: np.ndarray, hole: np.ndarray, surfaces: np.ndarray | None, *, height: int = 256, device: str = "auto"
) -> np.ndarray:
    """`lama` inpainter (`pipeline.background.inpaint.Inpainter`): Big-LaMa on the `device`
    setting's torch device at working height `height` (rows), blended into the
    full-resolution (H, 2H, 3) uint8 panorama."""
    module = load(BIG_LAMA, resolve_device(device))
    h = min(height, rgb.shape[0])
    small = resize(rgb, h, cv2.INTER_AREA)
    small_hole = resize(hole.astype(np.float32), h, cv2.INTER_AREA) > 0
    return blend(rgb, fill(module, small, small_hole), hole)
