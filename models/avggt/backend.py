"""Align backend `a-vggt`: the object transform from one forward pass of Alignment-VGGT
(paper section 3.2), batched over the scene's objects.

The checkpoint is `align.avggt_weights` (a server path), default
`$PANO3D_MODELS_DIR/avggt/model.safetensors`; it runs on CUDA when there is one, else on
the CPU. With `align.upright` the rotation is projected to the nearest yaw about world
+Z (scale and translation kept), the product's upright prior.
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import torch

from models.avggt.decode import decode_transform
from models.avggt.inputs import network_inputs, object_views
from models.avggt.loading import load
from pipeline.errors import Pano3DError
from pipeline.scene import ObjectResult
from pipeline.stages.base import PipelineState, StageContext, StageOutput, run_per_object

#: Where the default checkpoint lives, relative to $PANO3D_MODELS_DIR.
DEFAULT_WEIGHTS = "avggt/model.safetensors"
#: Smallest scale per axis the backend places an object with (asset units -> metres).
MIN_SCALE = 1e-2
_cache: dict[tuple[str, float, str], torch.nn.Module] = {}
_lock = threading.Lock()


def weights_path(setting: str | None) -> Path:
    from pipeline.registry import models_dir

    return Path(setting).expanduser() if setting else models_dir() / DEFAULT_WEIGHTS


def model_for(path: Path, device: str):
    """The checkpoint's model, loaded once per (file, modification time, device)."""
    if not path.is_file():
        raise Pano3DError(
            f"align.backend=a-vggt: no checkpoint at {path}; train one (python -m models.avggt.train) "
            "and put it there or set align.avggt_weights"
        )
    key = (str(path.resolve()), path.stat().st_mtime, device)
    with _lock:
        if key not in _cache:
            _cache.clear()  # one model at a time: a 1B checkpoint is 4.6 GB
            _cache[key] = load(path, device=device).eval()
        return _cache[key]


def upright(T: np.ndarray) -> np.ndarray:
    """T (4, 4) = [R | t] diag(S) with R replaced by the yaw about +Z nearest to it (max trace)."""
    A = T[:3, :3]
    S = np.linalg.norm(A, axis=0)
    R = A / S
    yaw = np.arctan2(R[1, 0] - R[0, 1], R[0, 0] + R[1, 1])
    c, s = np.cos(yaw), np.sin(yaw)
    out = T.copy()
    out[:3, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.diag(S)
    return out


@torch.no_grad()
def predict(model, views: list[dict[str, np.ndarray]], device: str) -> np.ndarray:
    """[B, 4, 4] object transforms of B objects' `inputs.object_views`."""
    f64 = lambda key: torch.as_tensor(np.stack([v[key] for v in views]), dtype=torch.float64)  # noqa: E731
    crop_c2w, crop_fov, render_c2w, render_fov = f64("crop_c2w"), f64("crop_fov"), f64("render_c2w"), f64("render_fov")
    inputs = network_inputs(
        np.stack([v["images"] for v in views]),
        np.stack([v["depths"] for v in views]),
        crop_fov,
        render_c2w,
        render_fov,
        device,
    )
    out = model(**inputs)
    scale = out.scale.double().cpu() if out.scale_list else torch.ones(len(views), 3, dtype=torch.float64)
    # The head's ReLU can give a zero scale, which would flatten the object to nothing.
    scale = scale.clamp(min=MIN_SCALE)
    return decode_transform(out.poses.double().cpu(), scale, crop_c2w, render_c2w).numpy()


def align(state: PipelineState, ctx: StageContext) -> StageOutput:
    from pipeline.align.placement import per_object_top_k

    cfg = ctx.config.align
    device = str(ctx.device)
    model = model_for(weights_path(cfg.avggt_weights), device)

    def one(obj: ObjectResult) -> None:
        view = state.crops.get(obj.name)
        if view is None or obj.asset is None or obj.asset.mesh is None:
            raise Pano3DError("no crop or asset to align (an earlier stage did not produce one)")
        T = predict(model, [object_views(view, obj.asset.mesh, model.cfg.img_size)], device)[0]
        obj.place("align", upright(T) if cfg.upright else T)

    run_per_object(ctx, state, per_object_top_k(state, ctx, one))  # generate.top_k candidates, best kept
    return {"objects": state.objects}
