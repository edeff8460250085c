"""Align backend `a-vggt`: the object transform from one forward pass of Alignment-VGGT
(paper section 3.2), batched over the scene's objects.

The checkpoint is `align.avggt_weights` (a server path), by default the one trained
here and shipped in `models/avggt/weights/` (docs/avggt.md); it runs on CUDA when there
is one, else on the CPU. With `align.upright` the rotation is projected to the nearest
yaw about world +Z (scale and translation kept), the product's upright prior.
`predict_transform` is the same prediction for one object, which `align.init=a-vggt`
gives render-compare as its hypothesis.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from models.avggt.decode import decode_transform
from models.avggt.inputs import network_inputs, object_views
from models.avggt.loading import load
from models.cache import ModelCache
from pipeline.errors import Pano3DError
from pipeline.geometry.transforms import upright
from pipeline.scene import ObjectResult
from pipeline.stages.base import PipelineState, StageContext, StageOutput, run_per_object

#: The checkpoint shipped with the package (pipeline.backends.AVGGT_SHIPPED declares the same file).
SHIPPED_WEIGHTS = Path(__file__).resolve().parent / "weights" / "model.safetensors"
#: Smallest scale per axis the backend places an object with (asset units -> metres).
MIN_SCALE = 1e-2
#: One model at a time: a 1B checkpoint is 4.6 GB.
_cache = ModelCache(keep=1)


def weights_path(setting: str | None) -> Path:
    return Path(setting).expanduser() if setting else SHIPPED_WEIGHTS


def describe(path: Path) -> str:
    """One line on a checkpoint from its model card (no weights read): path, preset,
    steps and the last validation figures."""
    from models.avggt.loading import read_card

    cfg, card = read_card(path)
    val = card.get("validation") or {}
    figures = (
        f"; validation: rotation {val['val_rot_deg_median']:.1f} deg (median), centre {val['val_centre_m_mean']:.3f} m"
        if "val_rot_deg_median" in val and "val_centre_m_mean" in val
        else ""
    )
    return (
        f"checkpoint {path} (preset {card.get('preset', '?')}, {cfg.img_size}-px views, width {cfg.embed_dim}, "
        f"{card.get('step', '?')} step(s){figures}); align.avggt_weights picks another"
    )


def model_for(path: Path, device: str):
    """The checkpoint's model, loaded once per (file, modification time, device)."""
    if not path.is_file():
        raise Pano3DError(
            f"align.backend=a-vggt: no checkpoint at {path}; train one (python -m models.avggt.train) "
            "and put it there or set align.avggt_weights"
        )
    key = (str(path.resolve()), path.stat().st_mtime, device)
    return _cache.get_or_load(key, lambda: load(path, device=device).eval())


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


def predict_transform(view, mesh, cfg, device: str) -> np.ndarray:
    """(4, 4) transform of one object (its CropView and local-frame asset mesh) under the
    align config `cfg` (its checkpoint, `upright`)."""
    model = model_for(weights_path(cfg.avggt_weights), device)
    T = predict(model, [object_views(view, mesh, model.cfg.img_size)], device)[0]
    return upright(T) if cfg.upright else T


def align(state: PipelineState, ctx: StageContext) -> StageOutput:
    from pipeline.align.placement import per_object_top_k

    cfg = ctx.config.align
    device = str(ctx.device)
    model_for(
        weights_path(cfg.avggt_weights), device
    )  # a missing or broken checkpoint fails the stage, not each object

    def one(obj: ObjectResult) -> None:
        view = state.crops.get(obj.name)
        if view is None or obj.asset is None or obj.asset.mesh is None:
            raise Pano3DError("no crop or asset to align (an earlier stage did not produce one)")
        obj.place("align", predict_transform(view, obj.asset.mesh, cfg, device))

    run_per_object(ctx, state, per_object_top_k(state, ctx, one))  # generate.top_k candidates, best kept
    return {"objects": state.objects}
