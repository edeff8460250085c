"""Image-to-3D generators (`generate.backend=trellis`, `hunyuan3d`): the crop's
`view.rgba` (object centred, background transparent) to an asset in the local frame.

Each model's package is imported only when its backend runs (TRELLIS is installed from
its repository, Hunyuan3D-2 as `hy3dgen`); their registrations declare the packages and
weights so `pano3d info` / `pano3d models` say what is missing. What this module adds,
and what the suite tests on stand-ins of the packages' output types:

- **Frames** (../shared/docs/model_apis.md section 1.8): TRELLIS decodes into the unit
  cube [-0.5, 0.5]^3 with +Z up and an arbitrary yaw (the aligner estimates the yaw:
  the asset's front is only nominal); its mesh is taken as is (+Z up) and its
  Gaussians (`get_xyz`, `get_scaling`, `get_rotation` w-first, `get_opacity`,
  `get_features` SH DC) go through the same similarity (`transform_gaussians`).
  Hunyuan3D-2's shape pipeline returns a `trimesh.Trimesh`, taken as glTF axes (+Y up,
  front +Z) like its exported GLBs (not checked against a run here).
- **Cache**: every generated asset is stored under $PANO3D_CACHE/generated/<model>/ by
  (sha256 of the crop, model, seed), so a resumed job does not generate it again.
- **Fallback**: the library ranks every object too; an object whose generation fails
  gets the library's candidates, with a warning naming the failure. A generated asset
  comes first, the library's candidates after it (for `generate.top_k`).
"""

from __future__ import annotations

import hashlib
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from pipeline.assets import normalize_to_local_frame
from pipeline.assets.frame import local_frame_transform
from pipeline.errors import Pano3DError
from pipeline.generators.cache import cache_root
from pipeline.geometry.gaussians import Gaussians, transform_gaussians
from pipeline.registry import ModelWeights, weight_path
from pipeline.scene import Asset, CropView, ObjectResult
from pipeline.stages.base import PipelineState, StageContext, StageOutput
from pipeline.stages.generate import run_library


def _logit(p: np.ndarray) -> np.ndarray:
    p = np.clip(p, 1e-6, 1 - 1e-6)
    return np.log(p / (1 - p))


def _numpy(t: Any) -> np.ndarray:
    """A tensor (any device) or array as a float64 NumPy array."""
    if hasattr(t, "detach"):
        t = t.detach().float().cpu().numpy()
    return np.asarray(t, dtype=np.float64)


def to_local(mesh: trimesh.Trimesh, up: str, front: str | None) -> tuple[trimesh.Trimesh, np.ndarray]:
    """`mesh` in the asset local frame and the (4, 4) similarity that took it there."""
    local = normalize_to_local_frame(mesh, up=up, front=front)
    return local, local_frame_transform(mesh.vertices, up, front)


def trellis_asset(outputs: dict[str, list[Any]]) -> Asset:
    """Asset from `TrellisImageTo3DPipeline.run(..., formats=["mesh", "gaussian"])`'s dict:
    the first sample's mesh (vertex colours from `vertex_attrs[:, :3]` when given) and
    Gaussians, both in the local frame (module docstring)."""
    result = outputs["mesh"][0]
    if not getattr(result, "success", True):
        raise Pano3DError("TRELLIS decoded an empty mesh for this crop")
    vertices, faces = _numpy(result.vertices), _numpy(result.faces).astype(np.int64)
    colours = None
    if getattr(result, "vertex_attrs", None) is not None:
        colours = (np.clip(_numpy(result.vertex_attrs)[:, :3], 0, 1) * 255).astype(np.uint8)
    mesh = trimesh.Trimesh(vertices, faces, vertex_colors=colours, process=False)
    local, T = to_local(mesh, up="+z", front=None)
    gaussians = None
    if outputs.get("gaussian"):
        g = outputs["gaussian"][0]
        native = Gaussians(
            means=_numpy(g.get_xyz),
            log_scales=np.log(np.maximum(_numpy(g.get_scaling), 1e-12)),
            quats=_numpy(g.get_rotation),
            opacity_logits=_logit(_numpy(g.get_opacity).reshape(-1)),
            sh_dc=_numpy(g.get_features).reshape(len(_numpy(g.get_xyz)), -1, 3)[:, 0],
            sh_rest=np.zeros((len(_numpy(g.get_xyz)), 0, 3)),
        )
        gaussians = transform_gaussians(native, T)
    return Asset(source="trellis:generated", mesh=local, gaussians=gaussians, score=1.0)


def hunyuan_asset(mesh: trimesh.Trimesh) -> Asset:
    """Asset from the `trimesh.Trimesh` Hunyuan3D-2's shape pipeline returns (glTF axes)."""
    local, _ = to_local(mesh, up="+y", front="+z")
    return Asset(source="hunyuan3d:generated", mesh=local, score=1.0)


@dataclass(frozen=True)
class ImageTo3D:
    """One image-to-3D model: its weights, how to load them and how to run one crop."""

    name: str
    weights: ModelWeights
    load: Callable[[Path], Any]
    run: Callable[[Any, np.ndarray, int], Asset]


def crop_key(view: CropView, model: str, seed: int) -> str:
    """sha256 of the crop's RGBA pixels and shape, the model and the seed (hex, 32 characters)."""
    rgba = np.ascontiguousarray(view.rgba)
    h = hashlib.sha256(f"{model}:{seed}:{rgba.shape}".encode())
    h.update(rgba.tobytes())
    return h.hexdigest()[:32]


def _save(asset: Asset, path: Path) -> None:
    assert asset.mesh is not None
    arrays: dict[str, np.ndarray] = {"vertices": asset.mesh.vertices, "faces": asset.mesh.faces}
    colours = getattr(asset.mesh.visual, "vertex_colors", None)
    if colours is not None and len(colours) == len(asset.mesh.vertices):
        arrays["colours"] = np.asarray(colours)
    if asset.gaussians is not None:
        g = asset.gaussians
        arrays |= {"means": g.means, "log_scales": g.log_scales, "quats": g.quats}
        arrays |= {"opacity_logits": g.opacity_logits, "sh_dc": g.sh_dc, "sh_rest": g.sh_rest}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, allow_pickle=False, **arrays)
    tmp.replace(path)  # whole or absent, for a job resumed after a crash


def _load(path: Path, source: str) -> Asset:
    with np.load(path) as f:
        mesh = trimesh.Trimesh(f["vertices"], f["faces"], vertex_colors=f.get("colours"), process=False)
        gaussians = None
        if "means" in f:
            gaussians = Gaussians(
                f["means"], f["log_scales"], f["quats"], f["opacity_logits"], f["sh_dc"], f["sh_rest"]
            )
    return Asset(source=source, mesh=mesh, gaussians=gaussians, score=1.0)


def generate_cached(model: ImageTo3D, view: CropView, seed: int, cache: Path, loaded: Callable[[], Any]) -> Asset:
    """The model's asset for the crop: from `cache` when this (crop, model, seed) was made
    before, else generated by `model.run(loaded(), view.rgba, seed)` and stored; its
    source is "<model>:<crop key>"."""
    key = crop_key(view, model.name, seed)
    path = cache / "generated" / model.name / f"{key}.npz"
    if not path.is_file():
        _save(model.run(loaded(), np.asarray(view.rgba), seed), path)
    # Read back even when just made, so a fresh asset and a cached one are the same.
    return _load(path, f"{model.name}:{key}")


def run_generator(model: ImageTo3D, state: PipelineState, ctx: StageContext) -> StageOutput:
    """The generate stage with `model` first and the library behind it, per object (module docstring)."""
    cfg = ctx.config.generate
    cache = cache_root(cfg.cache_dir)
    lock = threading.RLock()  # one model per process, one call at a time (the models seed global RNGs)
    pipelines: list[Any] = []

    def loaded() -> Any:
        if not pipelines:
            pipelines.append(model.load(weight_path(model.weights)))
        return pipelines[0]

    def first(obj: ObjectResult, view: CropView, library: Callable[[], list[Asset]]) -> list[Asset]:
        try:
            with lock:
                asset = generate_cached(model, view, ctx.config.seed, cache, loaded)
        except Exception as exc:  # whatever the model raised for this crop: the library stands in
            obj.warnings.append(
                f"{model.name} could not generate this object ({type(exc).__name__}: {exc}); "
                "the library's asset stands in"
            )
            return library()
        return [asset, *library()]

    return run_library(state, ctx, first=first)


def _trellis_load(folder: Path) -> Any:
    from trellis.pipelines import TrellisImageTo3DPipeline

    pipe = TrellisImageTo3DPipeline.from_pretrained(str(folder))
    pipe.cuda()
    return pipe


def _trellis_run(pipe: Any, rgba: np.ndarray, seed: int) -> Asset:
    from PIL import Image

    # RGBA with a transparent background: TRELLIS' preprocessing then skips rembg (model_apis.md 1.7).
    return trellis_asset(pipe.run(Image.fromarray(rgba, "RGBA"), seed=seed, formats=["mesh", "gaussian"]))


def _hunyuan_load(folder: Path) -> Any:
    from hy3dgen.shapegen import Hunyuan3DDiTFlowMatchingPipeline

    return Hunyuan3DDiTFlowMatchingPipeline.from_pretrained(str(folder.parent), subfolder=folder.name)


def _hunyuan_run(pipe: Any, rgba: np.ndarray, seed: int) -> Asset:
    import torch
    from PIL import Image

    return hunyuan_asset(pipe(image=Image.fromarray(rgba, "RGBA"), generator=torch.manual_seed(seed))[0])


def trellis(state: PipelineState, ctx: StageContext) -> StageOutput:
    """`generate.backend=trellis`."""
    from pipeline.backends import TRELLIS_IMAGE_LARGE

    return run_generator(ImageTo3D("trellis", TRELLIS_IMAGE_LARGE, _trellis_load, _trellis_run), state, ctx)


def hunyuan3d(state: PipelineState, ctx: StageContext) -> StageOutput:
    """`generate.backend=hunyuan3d`."""
    from pipeline.backends import HUNYUAN3D

    return run_generator(ImageTo3D("hunyuan3d", HUNYUAN3D, _hunyuan_load, _hunyuan_run), state, ctx)
