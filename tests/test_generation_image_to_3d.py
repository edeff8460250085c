"""Image-to-3D adapters (`generate.backend=trellis`, `amodal3r`, `hunyuan3d`) on stand-ins
of their packages' documented output types: TRELLIS' (and Amodal3R's) `MeshExtractResult`
and `Gaussian` (tensors with the fields and activations of model_apis.md 1.5-1.6, 1.13),
Amodal3R's `run_multi_image` call, and Hunyuan3D-2's `trimesh.Trimesh` (untextured from the
shape pipeline, UV-textured from the paint pipeline). The models themselves are not run
here (their packages need a CUDA build and gigabytes of weights); what is tested is our
code around them: frame conversion, normalisation, Gaussian conversion, the visibility
mask, the texture's colours, the device, the cache by (crop, model, seed) across a
resumed job and the per-object fallback to the library, through the real generate stage."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import trimesh
from test_generators import cache_dir, stage_context, stage_state, tiny_library  # noqa: F401  (fixtures)

from models.generation import image_to_3d
from models.generation.image_to_3d import (
    Crop,
    HunyuanPipelines,
    ImageTo3D,
    amodal_mask,
    crop_key,
    generate_cached,
    hunyuan_asset,
    occluded_in_view,
    run_generator,
    trellis_asset,
)
from pipeline import registry
from pipeline.backends import HUNYUAN3D_DELIGHT, HUNYUAN3D_PAINT, dinov2_in_torch_hub
from pipeline.commands.models import model_rows
from pipeline.errors import Pano3DError
from pipeline.geometry import PinholeCamera
from pipeline.registry import ModelWeights
from pipeline.scene import Instance, Panorama, SceneInputs
from pipeline.stages.base import PipelineState


@dataclasses.dataclass
class MeshExtractResult:
    """Stand-in with the fields of trellis.representations.MeshExtractResult."""

    vertices: torch.Tensor
    faces: torch.Tensor
    vertex_attrs: torch.Tensor | None = None
    success: bool = True


@dataclasses.dataclass
class Gaussian:
    """Stand-in with the activated properties of trellis.representations.Gaussian."""

    get_xyz: torch.Tensor
    get_scaling: torch.Tensor
    get_rotation: torch.Tensor
    get_opacity: torch.Tensor
    get_features: torch.Tensor


def _trellis_box() -> dict:
    # A box 0.4 x 0.2 x 0.8 (tall along Z, TRELLIS' up) off-centre in the unit cube.
    box = trimesh.creation.box((0.4, 0.2, 0.8))
    box.apply_translation((0.05, -0.1, 0.0))
    v = torch.tensor(box.vertices, dtype=torch.float32)
    colours = torch.rand(len(v), 6)  # colour channels first, then others
    n = len(v)
    g = Gaussian(
        get_xyz=v.clone(),
        get_scaling=torch.full((n, 3), 0.01),
        get_rotation=torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(n, 1),
        get_opacity=torch.full((n, 1), 0.8),
        get_features=torch.full((n, 1, 3), 0.5),
    )
    return {"mesh": [MeshExtractResult(v, torch.tensor(box.faces), colours)], "gaussian": [g]}


def test_trellis_output_becomes_a_local_frame_asset_with_its_gaussians():
    out = _trellis_box()
    asset = trellis_asset(out)
    # +Z stays up; centred; largest side 1 (0.8 -> 1: scale 1.25).
    np.testing.assert_allclose(asset.mesh.extents, [0.5, 0.25, 1.0], atol=1e-6)
    np.testing.assert_allclose(asset.mesh.bounds.sum(axis=0), 0.0, atol=1e-6)
    colours = asset.mesh.visual.vertex_colors[:, :3]
    np.testing.assert_array_equal(colours, (out["mesh"][0].vertex_attrs[:, :3].numpy() * 255).astype(np.uint8))
    g = asset.gaussians
    # The Gaussians moved with the mesh (they sat on its vertices), scales by 1.25, the rest kept.
    np.testing.assert_allclose(g.means, asset.mesh.vertices, atol=1e-6)
    np.testing.assert_allclose(np.exp(g.log_scales), 0.0125, rtol=1e-5)
    np.testing.assert_allclose(1 / (1 + np.exp(-g.opacity_logits)), 0.8, rtol=1e-5)
    np.testing.assert_allclose(g.sh_dc, 0.5)
    np.testing.assert_allclose(np.abs(g.quats[:, 0]), 1.0, atol=1e-6)


def test_an_empty_trellis_mesh_is_an_error():
    out = _trellis_box()
    out["mesh"][0].success = False
    with pytest.raises(Pano3DError, match="empty mesh"):
        trellis_asset(out)


def test_hunyuan_mesh_in_gltf_axes_becomes_z_up():
    box = trimesh.creation.box((0.4, 2.0, 0.8))  # glTF: tall along +Y, front +Z
    box.apply_translation((3.0, 1.0, -2.0))
    asset = hunyuan_asset(box)
    np.testing.assert_allclose(asset.mesh.extents, [0.2, 0.4, 1.0], atol=1e-6)
    np.testing.assert_allclose(asset.mesh.bounds.sum(axis=0), 0.0, atol=1e-6)


class Counting:
    """A model whose run returns the TRELLIS stand-in's asset and counts its loads (with
    the device asked for) and calls; fails for crops whose alpha is empty (like a model
    given nothing to see), and every load when `broken`."""

    def __init__(self, broken: bool = False) -> None:
        self.calls, self.loads, self.broken = 0, [], broken

    def load(self, folder, on):
        self.loads.append(on)
        if self.broken:
            raise RuntimeError("CUDA out of memory")
        return "pipe"

    def run(self, pipe, crop: Crop, seed: int):
        self.calls += 1
        if not crop.rgba[..., 3].any():
            raise RuntimeError("nothing to generate")
        return trellis_asset(_trellis_box())

    def model(self) -> ImageTo3D:
        return ImageTo3D("stand-in", ModelWeights("stand-in", "none", "none"), self.load, self.run)


def test_generated_assets_are_cached_by_crop_model_and_seed(tiny_library, tmp_path):  # noqa: F811
    state = stage_state(tiny_library, {"chair_0": "chair"}, {})
    crop = Crop(state.crops["chair_0"].rgba)
    counting = Counting()
    first = generate_cached(counting.model(), crop, 0, tmp_path, lambda: "pipe")
    again = generate_cached(counting.model(), crop, 0, tmp_path, lambda: "pipe")
    assert counting.calls == 1 and again.source == first.source == f"stand-in:{crop_key(crop, 'stand-in', 0)}"
    np.testing.assert_array_equal(again.mesh.vertices, first.mesh.vertices)
    np.testing.assert_array_equal(again.mesh.visual.vertex_colors, first.mesh.visual.vertex_colors)
    np.testing.assert_array_equal(again.gaussians.means, first.gaussians.means)
    generate_cached(counting.model(), crop, 1, tmp_path, lambda: "pipe")  # another seed: generated again
    assert counting.calls == 2
    # Another visibility mask is another input (Amodal3R's): generated again.
    hidden = np.zeros(crop.rgba.shape[:2], bool)
    hidden[:5] = True
    assert crop_key(Crop(crop.rgba, hidden), "stand-in", 0) != crop_key(crop, "stand-in", 0)
    generate_cached(counting.model(), Crop(crop.rgba, hidden), 0, tmp_path, lambda: "pipe")
    assert counting.calls == 3


def _with_device(ctx, device: str):
    return dataclasses.replace(ctx, config=ctx.config.model_copy(update={"device": device}))


def test_a_resumed_job_loads_and_generates_nothing_again(tiny_library, tmp_path):  # noqa: F811
    state = stage_state(tiny_library, {"chair_0": "chair", "chair_1": "chairRounded"}, {})
    ctx = stage_context(tmp_path, tiny_library, tmp_path / "cache")
    before = Counting()
    out = run_generator(before.model(), state, ctx)
    assert before.calls == 2 and len(before.loads) == 1
    # A new process (a worker resuming the job) with a fresh model: everything from the cache.
    after = Counting()
    again = run_generator(
        after.model(), stage_state(tiny_library, {"chair_0": "chair", "chair_1": "chairRounded"}, {}), ctx
    )
    assert after.calls == 0 and after.loads == []
    for name in ("chair_0", "chair_1"):
        assert again["objects"][name].asset.source == out["objects"][name].asset.source
        np.testing.assert_array_equal(
            again["objects"][name].asset.mesh.vertices, out["objects"][name].asset.mesh.vertices
        )


def test_the_model_loads_on_the_device_setting_and_a_missing_gpu_fails_the_stage(tiny_library, tmp_path):  # noqa: F811
    state = stage_state(tiny_library, {"chair_0": "chair"}, {})
    counting = Counting()
    run_generator(counting.model(), state, _with_device(stage_context(tmp_path, tiny_library, tmp_path / "c"), "cpu"))
    assert counting.loads == [torch.device("cpu")]
    if torch.cuda.is_available():
        return  # the refusal is for machines without CUDA
    ctx = _with_device(stage_context(tmp_path, tiny_library, tmp_path / "other"), "cuda")
    with pytest.raises(Pano3DError, match="device=cuda but torch sees no CUDA device"):
        run_generator(Counting().model(), stage_state(tiny_library, {"chair_0": "chair"}, {}), ctx)


def test_a_worker_loads_the_model_once_for_all_its_jobs(tiny_library, tmp_path):  # noqa: F811
    """Two jobs in one process (different crops, different caches): one load, warm for the second."""
    counting = Counting()
    for job in ("a", "b"):
        ctx = stage_context(tmp_path / job, tiny_library, tmp_path / job / "cache")
        run_generator(counting.model(), stage_state(tiny_library, {"chair_0": "chair"}, {}), ctx)
    assert counting.calls == 2 and len(counting.loads) == 1


def test_a_model_that_fails_to_load_is_tried_once_and_the_library_stands_in(tiny_library, tmp_path):  # noqa: F811
    state = stage_state(tiny_library, {"chair_0": "chair", "chair_1": "chairRounded"}, {})
    broken = Counting(broken=True)
    out = run_generator(broken.model(), state, stage_context(tmp_path, tiny_library, tmp_path / "cache"))
    assert len(broken.loads) == 1 and broken.calls == 0
    for obj in out["objects"].values():
        assert obj.status != "failed" and obj.asset.source.startswith("library:")
        assert any("CUDA out of memory" in w and "library's asset stands in" in w for w in obj.warnings)


def test_stage_puts_the_generated_asset_first_and_falls_back_to_the_library_alone(
    tiny_library,  # noqa: F811
    cache_dir,  # noqa: F811
    tmp_path,
):
    state = stage_state(tiny_library, {"chair_0": "chair", "chair_1": "chairRounded"}, {})
    blank = state.crops["chair_1"]
    state.crops["chair_1"] = dataclasses.replace(blank, rgba=np.zeros_like(blank.rgba))
    counting = Counting()
    out = run_generator(counting.model(), state, stage_context(tmp_path, tiny_library, cache_dir))
    generated, fallen = out["objects"]["chair_0"], out["objects"]["chair_1"]
    assert generated.asset.source.startswith("stand-in:") and generated.asset.gaussians is not None
    assert [a.source.split(":")[0] for a in out["candidates"]["chair_0"][1:]] == ["library"] * (
        len(out["candidates"]["chair_0"]) - 1
    )
    assert fallen.status != "failed" and fallen.asset.source.startswith("library:")
    assert any("stand-in could not generate" in w and "nothing to generate" in w for w in fallen.warnings)


def test_probes_name_the_missing_packages_and_weights(tmp_path, monkeypatch):
    monkeypatch.setenv(registry.MODELS_DIR_ENV, str(tmp_path))
    for name, package in (("trellis", "trellis"), ("amodal3r", "amodal3r"), ("hunyuan3d", "hy3dgen")):
        why = registry.get("generate", name).available()
        assert not why.ok and package in why.reason, why
        assert registry.get("generate", name).device == "cuda"  # its jobs go to the gpu queue


def test_the_dinov2_probe_names_the_torch_hub_files(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    why = dinov2_in_torch_hub()
    assert not why.ok and "dinov2_vitl14_reg4_pretrain.pth" in why.reason and "torch.hub.load" in why.reason
    for path in ("hub/facebookresearch_dinov2_main/hubconf.py", "hub/checkpoints/dinov2_vitl14_reg4_pretrain.pth"):
        (tmp_path / path).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / path).write_text("x")
    assert dinov2_in_torch_hub().ok
    assert registry.get("generate", "amodal3r").probe is dinov2_in_torch_hub


def test_pano3d_models_lists_the_generators_and_hunyuans_optional_texture_models(tmp_path, monkeypatch):
    monkeypatch.setenv(registry.MODELS_DIR_ENV, str(tmp_path))
    rows = {r["backend"]: r for r in model_rows(load=False) if r["stage"] == "generate"}
    amodal = rows["amodal3r"]
    assert not amodal["ok"] and amodal["folder"] == str(tmp_path / "amodal3r") and "CC-BY-4.0" in amodal["licence"]
    assert amodal["fetch"] == "hf download Sm0kyWu/Amodal3R --local-dir $PANO3D_MODELS_DIR/amodal3r"
    assert rows["trellis"]["licence"] == "MIT"
    # A folder that only exists is not "loads": without a loader of ours, the files are checked.
    (tmp_path / "trellis-image-large").mkdir()
    trellis = next(r for r in model_rows(load=True) if r["backend"] == "trellis")
    assert not trellis["ok"] and "has no config.json" in trellis["status"]
    (tmp_path / "trellis-image-large" / "pipeline.json").write_text("{}")
    (tmp_path / "trellis-image-large" / "ckpts").mkdir()
    (tmp_path / "trellis-image-large" / "ckpts" / "flow.safetensors").write_bytes(b"x")
    trellis = next(r for r in model_rows(load=True) if r["backend"] == "trellis")
    assert trellis["ok"] and trellis["status"].startswith("present (files only")
    texture = [r for r in model_rows(load=False) if r["backend"] == "hunyuan3d (optional)"]
    assert [r["folder"] for r in texture] == [str(tmp_path / "hunyuan3d-2" / f) for f in PAINT_FOLDERS]
    assert all(f"--include '{f}/*'" in r["fetch"] for r, f in zip(texture, PAINT_FOLDERS))


PAINT_FOLDERS = ("hunyuan3d-paint-v2-0", "hunyuan3d-delight-v2-0")


def _panorama_state(masks: dict[str, np.ndarray], depth: np.ndarray | None = None) -> PipelineState:
    H = next(iter(masks.values())).shape[0]
    inputs = SceneInputs(
        Panorama(np.zeros((H, 2 * H, 3), np.uint8)), [Instance(n, "chair", m) for n, m in masks.items()]
    )
    return PipelineState(inputs=inputs, depth=depth)


def test_the_occluded_pixels_are_the_instances_in_front():
    H = 64
    chair, table, lamp = (np.zeros((H, 2 * H), bool) for _ in range(3))
    chair[30:40, 60:68] = True  # the object, standing at row 39
    table[34:46, 56:72] = True  # reaches lower: nearer (no depth)
    lamp[20:33, 66:70] = True  # stands higher: behind
    camera = PinholeCamera.look(0.0, -8.0, 60.0, 32, 32)  # looking at the centre column, a little down
    state = _panorama_state({"chair_0": chair, "table_0": table, "lamp_0": lamp})
    hidden = occluded_in_view(state, "chair_0", camera)
    from pipeline.geometry import perspective_crop

    table_in_view, _ = perspective_crop(table, 0.0, -8.0, 60.0, 32, interp="nearest")
    lamp_in_view, _ = perspective_crop(lamp, 0.0, -8.0, 60.0, 32, interp="nearest")
    assert lamp_in_view.any() and table_in_view.any()
    np.testing.assert_array_equal(hidden, table_in_view)
    # With depth the order is the depth's: the lamp 1 m away is in front of the chair at 3 m.
    depth = np.full((H, 2 * H), 5.0, np.float32)
    depth[chair], depth[table], depth[lamp] = 3.0, 4.0, 1.0
    np.testing.assert_array_equal(
        occluded_in_view(
            _panorama_state({"chair_0": chair, "table_0": table, "lamp_0": lamp}, depth), "chair_0", camera
        ),
        lamp_in_view,
    )


class Amodal3RPipeline:
    """Stand-in with the call of amodal3r.pipelines.Amodal3RImageTo3DPipeline.run_multi_image
    (lists of PIL images and 'L' masks; TRELLIS' output dict). Amodal3R itself is not run."""

    def __init__(self) -> None:
        self.calls = []

    def run_multi_image(self, images, masks, num_samples=1, seed=42, formats=("mesh", "gaussian"), **kwargs):
        self.calls.append((images, masks, seed, list(formats)))
        return _trellis_box()


def test_amodal3r_gets_the_visibility_mask_in_its_levels_and_gives_a_local_frame_asset():
    rgba = np.zeros((32, 32, 4), np.uint8)
    rgba[8:24, 8:20] = (200, 100, 50, 255)
    occluded = np.zeros((32, 32), bool)
    occluded[8:24, 16:28] = True  # an object in front covers the right of it (and beyond)
    pipe = Amodal3RPipeline()
    asset = image_to_3d._amodal3r_run(pipe, Crop(rgba, occluded), 7)
    ((image,), (mask,), seed, formats) = pipe.calls[0]
    assert image.mode == "RGB" and mask.mode == "L" and seed == 7 and formats == ["mesh", "gaussian"]
    levels = np.asarray(mask)
    assert np.array_equal(levels, amodal_mask(rgba[..., 3] > 127, occluded))
    assert (levels[8:24, 8:20] == 188).all() and (levels[8:24, 20:28] == 0).all() and levels[0, 0] == 255
    assert asset.source == "amodal3r:generated" and asset.gaussians is not None
    np.testing.assert_allclose(asset.mesh.extents, [0.5, 0.25, 1.0], atol=1e-6)  # TRELLIS' frame


def _textured_box() -> trimesh.Trimesh:
    """A box as Hunyuan3D-2's paint pipeline returns it: UV-mapped, a texture image (left half red, right blue)."""
    box = trimesh.creation.box((0.4, 2.0, 0.8))
    uv = np.where(box.vertices[:, :1] < 0, 0.25, 0.75) * np.array([[1.0, 0.0]]) + np.array([[0.0, 0.5]])
    texture = np.zeros((8, 8, 3), np.uint8)
    texture[:, :4] = (255, 0, 0)
    texture[:, 4:] = (0, 0, 255)
    from PIL import Image

    box.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(texture))
    return box


def test_hunyuan_runs_the_texture_stage_when_there_is_one():
    shape_calls = []

    def shape(image, generator):
        shape_calls.append(image.mode)
        return [trimesh.creation.box((0.4, 2.0, 0.8))]

    painted = []

    def paint(mesh, image):
        painted.append((len(mesh.vertices), image.mode))
        return _textured_box()

    rgba = np.zeros((16, 16, 4), np.uint8)
    rgba[4:12, 4:12] = 200
    asset = image_to_3d._hunyuan_run(HunyuanPipelines(shape, paint), Crop(rgba), 0)
    assert shape_calls == ["RGBA"] and painted == [(8, "RGBA")]
    colours = np.asarray(asset.mesh.visual.vertex_colors)[:, :3]
    left = asset.mesh.vertices[:, 0] < 0
    assert (colours[left] == (255, 0, 0)).all() and (colours[~left] == (0, 0, 255)).all()
    untextured = image_to_3d._hunyuan_run(HunyuanPipelines(shape, None), Crop(rgba), 0)
    np.testing.assert_allclose(untextured.mesh.extents, [0.2, 0.4, 1.0], atol=1e-6)


def test_hunyuan_without_its_texture_models_is_shape_only_and_says_why(tiny_library, tmp_path, monkeypatch):  # noqa: F811
    monkeypatch.setenv(registry.MODELS_DIR_ENV, str(tmp_path / "models"))
    note = image_to_3d.hunyuan_texture_missing()
    assert "shape only" in note and "hunyuan3d-paint-v2-0" in note and "hf download" in note
    for w in (HUNYUAN3D_PAINT, HUNYUAN3D_DELIGHT):
        folder = registry.weight_path(w)
        folder.mkdir(parents=True)
        (folder / "model_index.json").write_text("{}")
    note = image_to_3d.hunyuan_texture_missing()
    assert "hy3dgen.texgen does not import" in note  # hy3dgen is not installed here
    model = image_to_3d.hunyuan_model(ModelWeights("stand-in", "none", "none"))
    assert model.note == note and model.variant == "untextured"
    # The note reaches every object, generated or (a resumed job) from the cache; textured
    # assets would be cached apart from these.
    calls = []

    def load(folder, on):
        return HunyuanPipelines(
            lambda image, generator: calls.append(1) or [trimesh.creation.box((0.4, 2.0, 0.8))], None
        )

    shape_only = dataclasses.replace(model, load=load)
    for _ in range(2):
        state = stage_state(tiny_library, {"chair_0": "chair"}, {})
        obj = run_generator(shape_only, state, stage_context(tmp_path, tiny_library, tmp_path / "cache"))["objects"][
            "chair_0"
        ]
        assert obj.asset.source.startswith("hunyuan3d:") and any("hunyuan3d: shape only" in w for w in obj.warnings)
    assert len(calls) == 1
    crop = Crop(state.crops["chair_0"].rgba)
    textured = dataclasses.replace(shape_only, variant="textured")
    assert generate_cached(textured, crop, 0, tmp_path / "cache", lambda: load(None, None)).source != obj.asset.source
