"""Image-to-3D generators (`generate.backend=trellis`, `amodal3r`, `hunyuan3d`): the
crop's `view.rgba` (object centred, background transparent) to an asset in the local frame.

Each model's package is imported only when its backend runs (TRELLIS and Amodal3R are
installed from their repositories, Hunyuan3D-2 as `hy3dgen`); their registrations declare
the packages and weights so `pano3d info` / `pano3d models` say what is missing. Models
load on the job's `device` setting (`ctx.device`) when the first object needs them, and
stay loaded in the process for the worker's later jobs (`load_pipeline`). What this module
adds, and what the suite tests on stand-ins of the packages' output types:

- **Frames** (../shared/docs/model_apis.md section 1.8): TRELLIS decodes into the unit
  cube [-0.5, 0.5]^3 with +Z up and an arbitrary yaw (the aligner estimates the yaw:
  the asset's front is only nominal); its mesh is taken as is (+Z up) and its
  Gaussians (`get_xyz`, `get_scaling`, `get_rotation` w-first, `get_opacity`,
  `get_features` SH DC) go through the same similarity (`transform_gaussians`).
  Amodal3R (a TRELLIS fork, model_apis.md 1.13) has TRELLIS' output types and frame.
  Hunyuan3D-2's shape pipeline returns a `trimesh.Trimesh`, taken as glTF axes (+Y up,
  front +Z) like its exported GLBs (not checked against a run here); its texture
  pipeline's UV texture becomes vertex colours.
- **Occlusion**: TRELLIS and Hunyuan3D-2 get the crop with everything but the object
  transparent (occluders included). Amodal3R also gets its three-level visibility mask
  (`amodal_mask`: 255 background, 188 visible, 0 occluded), the occluded pixels being the
  other instances in front of this one (`occluded_in_view`).
- **Texture** (Hunyuan3D-2): `hy3dgen.texgen`'s paint pipeline runs after the shape when
  it imports (it needs compiled rasterizer extensions) and its two models are in
  `$PANO3D_MODELS_DIR`; otherwise the asset is the untextured shape and each object says
  why in a warning. Textured and untextured assets are cached apart.
- **Cache**: every generated asset is stored under $PANO3D_CACHE/generated/<model>/ by
  (sha256 of what the model is given: the crop, and its visibility mask for Amodal3R;
  the model; the seed), so a resumed job does not generate it again, nor load the model.
- **Fallback**: the library ranks every object too; an object whose generation fails
  gets the library's candidates, with a warning naming the failure (a model that fails
  to load is tried once per stage run, then every object falls back). A generated asset
  comes first, the library's candidates after it (for `generate.top_k`).
"""

from __future__ import annotations

import hashlib
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import trimesh

from models.cache import ModelCache, torch_device
from pipeline.assets import normalize_to_local_frame
from pipeline.assets.frame import local_frame_transform
from pipeline.errors import Pano3DError
from pipeline.generators.cache import cache_root
from pipeline.geometry import PinholeCamera
from pipeline.geometry.crop import crop_sample_map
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


def trellis_asset(outputs: dict[str, list[Any]], name: str = "trellis") -> Asset:
    """Asset from `TrellisImageTo3DPipeline.run(..., formats=["mesh", "gaussian"])`'s dict
    (or Amodal3R's `run_multi_image`, `name` "amodal3r"): the first sample's mesh (vertex
    colours from `vertex_attrs[:, :3]` when given) and Gaussians, both in the local frame
    (module docstring)."""
    result = outputs["mesh"][0]
    if not getattr(result, "success", True):
        raise Pano3DError(f"{name} decoded an empty mesh for this crop")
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
    return Asset(source=f"{name}:generated", mesh=local, gaussians=gaussians, score=1.0)


def hunyuan_asset(mesh: trimesh.Trimesh) -> Asset:
    """Asset from the `trimesh.Trimesh` Hunyuan3D-2's shape (or texture) pipeline returns
    (glTF axes); a UV texture is sampled into vertex colours."""
    if isinstance(mesh.visual, trimesh.visual.TextureVisuals):
        mesh = trimesh.Trimesh(
            mesh.vertices, mesh.faces, vertex_colors=mesh.visual.to_color().vertex_colors, process=False
        )
    local, _ = to_local(mesh, up="+y", front="+z")
    return Asset(source="hunyuan3d:generated", mesh=local, score=1.0)


@dataclass(frozen=True)
class Crop:
    """What a model is given for one object: `rgba` (h, w, 4) uint8 (`CropView.rgba`) and,
    for a model that takes it, `occluded` (h, w) bool: pixels of objects in front of it."""

    rgba: np.ndarray
    occluded: np.ndarray | None = None


@dataclass(frozen=True)
class ImageTo3D:
    """One image-to-3D model: its weights, how to load them on a torch device and how to
    run one crop; amodal: whether it takes the crop's occluded pixels; variant: what else
    decides its output here (Hunyuan3D-2: "textured" or "untextured"), part of the cache
    key; note: a sentence added to every object it makes (why a stage of it cannot run)."""

    name: str
    weights: ModelWeights
    load: Callable[[Path, Any], Any]
    run: Callable[[Any, Crop, int], Asset]
    amodal: bool = False
    variant: str = ""
    note: str = ""


def crop_key(crop: Crop, model: str, seed: int) -> str:
    """sha256 of the crop's RGBA pixels and shape (and its occluded pixels when given),
    the model and the seed (hex, 32 characters)."""
    rgba = np.ascontiguousarray(crop.rgba)
    h = hashlib.sha256(f"{model}:{seed}:{rgba.shape}".encode())
    h.update(rgba.tobytes())
    if crop.occluded is not None:
        h.update(b"occluded:" + np.packbits(np.asarray(crop.occluded, bool)).tobytes())
    return h.hexdigest()[:32]


def _nearness(mask: np.ndarray, depth: np.ndarray | None) -> float:
    """How near an instance is (larger: nearer): minus its median ray length where the
    depth measures it, else its lowest row (objects stand on the floor: the lower the
    contact, the nearer)."""
    if depth is not None:
        inside = depth[mask & np.isfinite(depth) & (depth > 0)]
        if len(inside):
            return -float(np.median(inside))
    rows = np.flatnonzero(mask.any(axis=1))
    return float(rows[-1]) if len(rows) else -np.inf


def occluded_in_view(state: PipelineState, name: str, camera: PinholeCamera) -> np.ndarray:
    """(h, w) bool on `camera` (a crop's): the pixels of the other instances nearer than
    `name` (`_nearness`, compared only when both measure the same way)."""
    masks = {i.name: np.asarray(i.mask, bool) for i in state.inputs.instances if i.mask is not None}
    H = next(iter(masks.values())).shape[0]
    depth = state.depth if state.depth is not None and state.depth.shape == (H, 2 * H) else None
    mine = _nearness(masks[name], depth)
    front = np.zeros((H, 2 * H), bool)
    for other, mask in masks.items():
        if other != name and _nearness(mask, depth) > mine:
            front |= mask
    map_x, map_y = crop_sample_map(camera, H)
    return cv2.remap(front.view(np.uint8), map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_WRAP) > 0


def amodal_mask(visible: np.ndarray, occluded: np.ndarray) -> np.ndarray:
    """(h, w) uint8 visibility mask in Amodal3R's levels: 188 the object's visible
    pixels, 0 the pixels hidden by objects in front, 255 the background."""
    out = np.full(visible.shape, 255, np.uint8)
    out[occluded & ~visible] = 0
    out[visible] = 188
    return out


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


def generate_cached(model: ImageTo3D, crop: Crop, seed: int, cache: Path, loaded: Callable[[], Any]) -> Asset:
    """The model's asset for the crop: from `cache` when this (crop, model, seed) was made
    before, else generated by `model.run(loaded(), crop, seed)` and stored; its source is
    "<model>:<crop key>"."""
    key = crop_key(crop, f"{model.name}/{model.variant}" if model.variant else model.name, seed)
    path = cache / "generated" / model.name / f"{key}.npz"
    if not path.is_file():
        _save(model.run(loaded(), crop, seed), path)
    # Read back even when just made, so a fresh asset and a cached one are the same.
    return _load(path, f"{model.name}:{key}")


#: Loaded image-to-3D pipelines, warm between a worker's jobs; one at a time (each holds
#: 1-2 B parameters on its device).
_pipelines = ModelCache(keep=1)


def load_pipeline(model: ImageTo3D, on: Any) -> Any:
    """`model`'s pipeline on torch device `on`, loaded once per process per (model, its
    loader, variant, folder, modification time, device)."""
    folder = weight_path(model.weights)
    stamp = folder.stat().st_mtime if folder.exists() else 0.0
    device = torch_device(on)
    key = (model.name, model.load, model.variant, str(folder.resolve()), stamp, str(device))
    return _pipelines.get_or_load(key, lambda: model.load(folder, device))


def run_generator(model: ImageTo3D, state: PipelineState, ctx: StageContext) -> StageOutput:
    """The generate stage with `model` first and the library behind it, per object (module docstring)."""
    cfg = ctx.config.generate
    cache = cache_root(cfg.cache_dir)
    on = ctx.device  # the device setting's errors (no CUDA here) are the job's, not one object's
    lock = threading.RLock()  # one model per process, one call at a time (the models seed global RNGs)
    failed: list[Exception] = []

    def loaded() -> Any:
        if failed:  # loading failed for an earlier object: it would fail again
            raise failed[0]
        try:
            return load_pipeline(model, on)  # the process's cache: loaded once
        except Exception as exc:
            failed.append(exc)
            raise

    def first(obj: ObjectResult, view: CropView, library: Callable[[], list[Asset]]) -> list[Asset]:
        try:
            with lock:
                occluded = occluded_in_view(state, obj.name, view.rgba_camera) if model.amodal else None
                asset = generate_cached(model, Crop(np.asarray(view.rgba), occluded), ctx.config.seed, cache, loaded)
        except Exception as exc:  # whatever the model raised for this crop: the library stands in
            obj.warnings.append(
                f"{model.name} could not generate this object ({type(exc).__name__}: {exc}); "
                "the library's asset stands in"
            )
            return library()
        if model.note:
            obj.warnings.append(f"{model.name}: {model.note}")
        return [asset, *library()]

    return run_library(state, ctx, first=first)


def _trellis_load(folder: Path, on: Any) -> Any:
    from trellis.pipelines import TrellisImageTo3DPipeline

    pipe = TrellisImageTo3DPipeline.from_pretrained(str(folder))
    pipe.to(on)
    return pipe


def _trellis_run(pipe: Any, crop: Crop, seed: int) -> Asset:
    from PIL import Image

    # RGBA with a transparent background: TRELLIS' preprocessing then skips rembg (model_apis.md 1.7).
    return trellis_asset(pipe.run(Image.fromarray(crop.rgba, "RGBA"), seed=seed, formats=["mesh", "gaussian"]))


def _amodal3r_load(folder: Path, on: Any) -> Any:
    from amodal3r.pipelines import Amodal3RImageTo3DPipeline

    pipe = Amodal3RImageTo3DPipeline.from_pretrained(str(folder))
    pipe.to(on)
    return pipe


def _amodal3r_run(pipe: Any, crop: Crop, seed: int) -> Asset:
    from PIL import Image

    assert crop.occluded is not None  # the stage computes it for an amodal model
    mask = amodal_mask(crop.rgba[..., 3] > 127, crop.occluded)
    # run_multi_image even for one view: its run() calls a preprocess_image the class lacks
    # (model_apis.md 1.13); it zeroes the occluded and background pixels of the RGB itself.
    outputs = pipe.run_multi_image(
        [Image.fromarray(np.ascontiguousarray(crop.rgba[..., :3]), "RGB")],
        [Image.fromarray(mask, "L")],
        seed=seed,
        formats=["mesh", "gaussian"],
    )
    return trellis_asset(outputs, "amodal3r")


@dataclass(frozen=True)
class HunyuanPipelines:
    """Hunyuan3D-2's shape pipeline and its texture pipeline (None: untextured)."""

    shape: Any
    paint: Any | None


def hunyuan_texture_missing() -> str:
    """Why Hunyuan3D-2's texture stage cannot run here ("" when it can): its two models
    are not in `$PANO3D_MODELS_DIR`, or `hy3dgen.texgen` does not import. Checked when the
    stage starts, without loading a model, so a cached asset gets the same note."""
    from pipeline.backends import HUNYUAN3D_DELIGHT, HUNYUAN3D_PAINT

    missing = [w for w in (HUNYUAN3D_PAINT, HUNYUAN3D_DELIGHT) if not w.present(weight_path(w)).ok]
    if missing:
        fetch = "; ".join(f"`{w.fetch_command()}`" for w in missing)
        return f"shape only, untextured: no texture model at {weight_path(missing[0])} (fetch: {fetch})"
    try:
        import hy3dgen.texgen.pipelines  # noqa: F401
    except ImportError as exc:
        return (
            f"shape only, untextured: hy3dgen.texgen does not import ({exc}); it needs the "
            "custom_rasterizer and differentiable_renderer extensions of the Hunyuan3D-2 repository built"
        )
    return ""


def _hunyuan_paint(on: Any) -> Any:
    """The texture pipeline on device `on` (`hunyuan_texture_missing` said it can run)."""
    from hy3dgen.texgen.pipelines import Hunyuan3DPaintPipeline, Hunyuan3DTexGenConfig

    from pipeline.backends import HUNYUAN3D_DELIGHT, HUNYUAN3D_PAINT

    # The config, not from_pretrained: that one looks the folders up in ~/.cache/hy3dgen or on the Hub.
    config = Hunyuan3DTexGenConfig(str(weight_path(HUNYUAN3D_DELIGHT)), str(weight_path(HUNYUAN3D_PAINT)))
    config.device = str(on)
    return Hunyuan3DPaintPipeline(config)


def _hunyuan_load(folder: Path, on: Any, textured: bool) -> HunyuanPipelines:
    import torch
    from hy3dgen.shapegen import Hunyuan3DDiTFlowMatchingPipeline

    dtype = torch.float16 if torch.device(on).type == "cuda" else torch.float32
    shape = Hunyuan3DDiTFlowMatchingPipeline.from_pretrained(
        str(folder.parent), subfolder=folder.name, device=str(on), dtype=dtype
    )
    return HunyuanPipelines(shape, _hunyuan_paint(on) if textured else None)


def _hunyuan_run(pipes: HunyuanPipelines, crop: Crop, seed: int) -> Asset:
    import torch
    from PIL import Image

    image = Image.fromarray(crop.rgba, "RGBA")
    mesh = pipes.shape(image=image, generator=torch.manual_seed(seed))[0]
    if pipes.paint is not None:
        mesh = pipes.paint(mesh, image=image)
    return hunyuan_asset(mesh)


def trellis(state: PipelineState, ctx: StageContext) -> StageOutput:
    """`generate.backend=trellis`."""
    from pipeline.backends import TRELLIS_IMAGE_LARGE

    return run_generator(ImageTo3D("trellis", TRELLIS_IMAGE_LARGE, _trellis_load, _trellis_run), state, ctx)


def amodal3r(state: PipelineState, ctx: StageContext) -> StageOutput:
    """`generate.backend=amodal3r`."""
    from pipeline.backends import AMODAL3R

    model = ImageTo3D("amodal3r", AMODAL3R, _amodal3r_load, _amodal3r_run, amodal=True)
    return run_generator(model, state, ctx)


def hunyuan3d(state: PipelineState, ctx: StageContext) -> StageOutput:
    """`generate.backend=hunyuan3d`."""
    from pipeline.backends import HUNYUAN3D

    return run_generator(hunyuan_model(HUNYUAN3D), state, ctx)


def hunyuan_model(weights: ModelWeights) -> ImageTo3D:
    """Hunyuan3D-2 as it can run here: textured, or shape only with the reason as its note."""
    why = hunyuan_texture_missing()

    def load(folder: Path, on: Any) -> HunyuanPipelines:
        return _hunyuan_load(folder, on, textured=not why)

    variant = "untextured" if why else "textured"
    return ImageTo3D("hunyuan3d", weights, load, _hunyuan_run, variant=variant, note=why)
