"""`background.layout=horizon`: the room layout of a panorama from HorizonNet.

The panorama is resized to the network's 1024 x 512 input and run once on the run's
device; its boundaries and corners (`postprocess`) give the floor polygon and the
ceiling ratio in units of the camera height. The metric scale is the pipeline's one
camera height, found as `background.layout=estimate` finds it
(`pipeline.background.layout.scale_of`): the given (or the objects') height, else the
floor's distance in a measured depth map below the network's floor boundary, else the
priors on camera and ceiling heights combined with the ratio. `Layout.source` says which:
"horizon", "horizon+depth" or "horizon+priors".

The object masks carry no evidence here (the network was trained on furnished rooms and
sees through them); they only keep the depth's floor pixels to the visible floor.
The caller checks the layout and falls back to the classical estimate
(`pipeline.stages.background.choose_layout`).
"""

from __future__ import annotations

import hashlib
from typing import Any

import cv2
import numpy as np

from models.layout import loading, postprocess
from models.layout.horizonnet import INPUT_SIZE
from pipeline.background.boundaries import Boundaries
from pipeline.background.layout import occlusion_mask, scale_of
from pipeline.errors import Pano3DError
from pipeline.scene import Layout

#: The last panorama's prediction, by (panorama digest, model), with the model itself (so
#: its id is not reused while the entry stands): the floor prior asks again for the same
#: panorama when its first room misses the objects' floor contacts.
_last: dict[tuple[str, int], tuple[Any, postprocess.Columns]] = {}


def predict(rgb: np.ndarray, on: Any = "cpu") -> postprocess.Columns:
    """HorizonNet's `Columns` for an (H, 2H, 3) uint8 panorama, the model on device `on`."""
    rgb = np.ascontiguousarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[1] != 2 * rgb.shape[0]:
        raise Pano3DError(f"panorama must be (H, 2H, 3), got shape {rgb.shape}")
    net = loading.load(on=on)
    key = (hashlib.blake2b(rgb.tobytes(), digest_size=16).hexdigest() + str(rgb.shape), id(net))
    if key not in _last:
        _last.clear()
        _last[key] = (net, _run(net, rgb))
    return _last[key][1]


def _run(net: Any, rgb: np.ndarray) -> postprocess.Columns:
    import torch

    rows, cols = INPUT_SIZE
    shrink = rgb.shape[0] > rows
    image = cv2.resize(rgb, (cols, rows), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_CUBIC)
    device = net.x_mean.device
    x = torch.from_numpy(np.ascontiguousarray(image)).to(device).permute(2, 0, 1)[None].float() / 255.0
    with torch.inference_mode():
        bon, cor = net(x)
    return postprocess.columns(bon[0].cpu().numpy(), cor[0].cpu().numpy(), rows)


def horizon_layout(
    rgb: np.ndarray,
    masks: list[np.ndarray],
    camera_height: float | None,
    *,
    depth: np.ndarray | None = None,
    manhattan: bool = True,
    on: Any = "cpu",
) -> Layout | str:
    """The room of an (H, 2H, 3) uint8 panorama (module docstring), or why the network's
    output gives none (the caller then falls back). masks: (H, 2H) bool object masks;
    camera_height: metres when fixed; depth: (H, 2H) measured ray length. Raises
    Pano3DError when the checkpoint does not load."""
    c = predict(rgb, on)
    ratio = postprocess.ceiling_ratio(c)
    try:
        polygon = postprocess.floor_polygon(c, manhattan)
    except Pano3DError as exc:
        return str(exc)
    ones = np.ones_like(c.lon)
    traced = Boundaries(c.floor_lat, ones, c.ceiling_lat, ones, ratio)
    height, source = scale_of(traced, occlusion_mask(masks, rgb.shape[:2]), camera_height, depth)
    return Layout(
        camera_height=float(height),
        ceiling_height=float(height * (1.0 + ratio)),
        polygon=polygon * height,
        source="horizon" + source.removeprefix("estimate"),
    )
