"""Image-to-3D adapters (`generate.backend=trellis`, `hunyuan3d`) on stand-ins of their
packages' documented output types: TRELLIS' `MeshExtractResult` and `Gaussian` (tensors
with the fields and activations of model_apis.md 1.5-1.6) and Hunyuan3D-2's
`trimesh.Trimesh`. The models themselves are not run here (their packages need a CUDA
build); what is tested is our code around them: frame conversion, normalisation,
Gaussian conversion, the cache by (crop, model, seed) and the per-object fallback to the
library, through the real generate stage."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import trimesh
from test_generators import cache_dir, stage_context, stage_state, tiny_library  # noqa: F401  (fixtures)

from models.generation.image_to_3d import (
    ImageTo3D,
    crop_key,
    generate_cached,
    hunyuan_asset,
    run_generator,
    trellis_asset,
)
from pipeline import registry
from pipeline.errors import Pano3DError
from pipeline.registry import ModelWeights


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
    """A model whose run returns the TRELLIS stand-in's asset and counts its calls;
    fails for crops whose alpha is empty (like a model given nothing to see)."""

    def __init__(self) -> None:
        self.calls = 0

    def run(self, pipe, rgba: np.ndarray, seed: int):
        self.calls += 1
        if not rgba[..., 3].any():
            raise RuntimeError("nothing to generate")
        return trellis_asset(_trellis_box())

    def model(self) -> ImageTo3D:
        return ImageTo3D("stand-in", ModelWeights("stand-in", "none", "none"), lambda folder: "pipe", self.run)


def test_generated_assets_are_cached_by_crop_model_and_seed(tiny_library, tmp_path):  # noqa: F811
    state = stage_state(tiny_library, {"chair_0": "chair"}, {})
    view = state.crops["chair_0"]
    counting = Counting()
    first = generate_cached(counting.model(), view, 0, tmp_path, lambda: "pipe")
    again = generate_cached(counting.model(), view, 0, tmp_path, lambda: "pipe")
    assert counting.calls == 1 and again.source == first.source == f"stand-in:{crop_key(view, 'stand-in', 0)}"
    np.testing.assert_array_equal(again.mesh.vertices, first.mesh.vertices)
    np.testing.assert_array_equal(again.mesh.visual.vertex_colors, first.mesh.visual.vertex_colors)
    np.testing.assert_array_equal(again.gaussians.means, first.gaussians.means)
    generate_cached(counting.model(), view, 1, tmp_path, lambda: "pipe")  # another seed: generated again
    assert counting.calls == 2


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
    for name, package in (("trellis", "trellis"), ("hunyuan3d", "hy3dgen")):
        why = registry.get("generate", name).available()
        assert not why.ok and package in why.reason, why
    assert registry.get("generate", "trellis").device == "cuda"  # its jobs go to the gpu queue
