"""`background.inpaint=lama`: Big-LaMa (Suvorov et al. 2022) filling the objects' holes.

The checkpoint is the TorchScript `big-lama.pt` the LaMa wrappers ship
(`pipeline.backends.BIG_LAMA`): ``model(image, mask)`` with image (1, 3, h, w) float RGB
in [0, 1], mask (1, 1, h, w) with 1 where to fill, both sides multiples of 8; it returns
(1, 3, h, w) in [0, 1]. A state-dict checkpoint needs LaMa's own architecture code and is
not read here.

The panorama is filled at the working height on a copy padded as a sphere
(`pipeline.background.inpaint.sphere_pad`): columns wrap across the seam and the rows
beyond each pole continue over it (half a turn round), so a hole on the seam or at a
pole is filled from the pixels that really surround it and the fill's first and last
columns agree. The fill is then blended into the full-resolution panorama inside the
hole only (`blend`), like the classical inpainters.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.backends import BIG_LAMA
from pipeline.background.inpaint import WRAP_PAD, blend, resize, sphere_pad
from pipeline.device import resolve_device
from pipeline.errors import Pano3DError
from pipeline.registry import ModelWeights, weight_path

#: LaMa's downsampling needs sides that are multiples of this.
MULTIPLE = 8
#: Rows continued over each pole, as a share of the working height.
POLE_PAD = 0.125

_cache: dict[tuple[str, float, str], Any] = {}
_lock = threading.Lock()


def load(weights: ModelWeights = BIG_LAMA, on: str | None = None) -> Any:
    """The TorchScript module in `weights`' file, in eval mode on `on` (default: CUDA
    when there is one); cached per (file, modification time, device)."""
    import torch

    path = weight_path(weights)
    fetch = f"fetch it on a machine with internet: `{weights.fetch_command()}`"
    if not path.is_file():
        raise Pano3DError(f"no Big-LaMa checkpoint {path} ({weights.source}); {fetch}")
    on = on or str(resolve_device("auto"))  # the job's device setting is not passed down here yet
    key = (str(path.resolve()), path.stat().st_mtime, on)
    with _lock:
        if key not in _cache:
            try:
                module = torch.jit.load(str(path), map_location=on)
            except Exception as exc:  # not TorchScript (a state dict, a truncated file): the user must replace it
                raise Pano3DError(
                    f"{path} does not load as a TorchScript LaMa ({type(exc).__name__}: {exc}); "
                    f"a state-dict checkpoint is not supported, {fetch}"
                ) from None
            _cache[key] = module.eval()
        return _cache[key]


def check(path: Path, on: str = "cpu") -> None:
    """``pano3d models``' check (and a worker's warm-up): the file loads on device `on`
    into the cache and fills a 64 x 128 hole to the right shape."""
    import torch

    module = load(ModelWeights(str(path.resolve()), BIG_LAMA.source, BIG_LAMA.licence), on=on)
    image, mask = torch.zeros(1, 3, 64, 128, device=on), torch.ones(1, 1, 64, 128, device=on)
    with torch.inference_mode():
        out = module(image, mask)
    if tuple(out.shape) != (1, 3, 64, 128):
        raise Pano3DError(f"{path} maps a (1, 3, 64, 128) image to {tuple(out.shape)}, not a LaMa fill")


def _round_up(n: int) -> int:
    return -(-n // MULTIPLE) * MULTIPLE


def fill(module: Any, rgb: np.ndarray, hole: np.ndarray) -> np.ndarray:
    """(h, 2h, 3) uint8: `module`'s fill of the (h, 2h) bool `hole` of an (h, 2h, 3) uint8
    panorama, run on its sphere padding (module docstring) and cropped back."""
    import torch

    h, w = hole.shape
    side, pole = max(1, int(w * WRAP_PAD)), max(1, int(h * POLE_PAD))
    # The extra rows and columns that make the sides multiples of 8 go to the bottom and right.
    bottom = pole + _round_up(h + 2 * pole) - (h + 2 * pole)
    right = side + _round_up(w + 2 * side) - (w + 2 * side)
    image = sphere_pad(rgb, pole, bottom, side, right)
    mask = sphere_pad(hole, pole, bottom, side, right)
    on = next(iter(module.parameters()), torch.zeros(0)).device
    x = torch.from_numpy(np.ascontiguousarray(image)).to(on).permute(2, 0, 1)[None].float() / 255.0
    m = torch.from_numpy(np.ascontiguousarray(mask)).to(on)[None, None].float()
    with torch.inference_mode():
        out = module(x, m)[0].permute(1, 2, 0).clamp(0, 1).cpu().numpy()
    return np.round(out[pole : pole + h, side : side + w] * 255.0).astype(np.uint8)


def inpaint_lama(rgb: np.ndarray, hole: np.ndarray, surfaces: np.ndarray | None, *, height: int = 256) -> np.ndarray:
    """`lama` inpainter (`pipeline.background.inpaint.Inpainter`): Big-LaMa at working
    height `height` (rows), blended into the full-resolution (H, 2H, 3) uint8 panorama."""
    h = min(height, rgb.shape[0])
    small = resize(rgb, h, cv2.INTER_AREA)
    small_hole = resize(hole.astype(np.float32), h, cv2.INTER_AREA) > 0
    return blend(rgb, fill(load(), small, small_hole), hole)
