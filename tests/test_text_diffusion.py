"""`text.backend=diffusion` on a tiny random-initialised diffusers pipeline of the classes
it loads (`generation_helpers`), saved in a temporary $PANO3D_MODELS_DIR and loaded
through the production path. Its panoramas are noise: the tests check the shape, the
seam (the wrapped convolutions make longitude periodic) and the errors."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("diffusers", reason="text.backend=diffusion needs the `models` extra (diffusers)")

import torch
from generation_helpers import save_panorama_diffusion
from pydantic import ValidationError

from models.cache import ModelCache
from models.generation import diffusion
from pipeline import registry
from pipeline.backends import PANORAMA_DIFFUSION
from pipeline.config import PipelineConfig
from pipeline.errors import Pano3DError
from service.schemas import TextRequestInfo
from worker.inputs import render_prompt

DETECT = {"segment": {"backend": "grounded-sam"}}


@pytest.fixture(scope="module")
def models_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("diffusion-models")
    save_panorama_diffusion(root / PANORAMA_DIFFUSION.path)
    return root


@pytest.fixture
def with_models(models_dir, monkeypatch):
    monkeypatch.setenv(registry.MODELS_DIR_ENV, str(models_dir))
    return models_dir


def _image(pipe, latents: torch.Tensor) -> np.ndarray:
    h, w = latents.shape[2] * pipe.vae_scale_factor, latents.shape[3] * pipe.vae_scale_factor
    out = pipe("a bedroom", height=h, width=w, num_inference_steps=2, latents=latents.clone(), output_type="np")
    return out.images[0].astype(np.float64) * 255.0


def test_panorama_is_2_to_1_at_the_size_the_model_allows(with_models):
    rgb = diffusion.generate("a bedroom with a bed", seed=3, size=100, steps=2)
    # 8 = the VAE's factor 4 x one UNet downsampling: 100 rows round down to 96.
    assert rgb.shape == (96, 192, 3) and rgb.dtype == np.uint8 and rgb.std() > 1
    assert np.array_equal(rgb, diffusion.generate("a bedroom with a bed", seed=3, size=100, steps=2))


def test_panorama_has_no_seam(with_models):
    pipe = diffusion.load(PANORAMA_DIFFUSION, "cpu")
    latents = torch.randn(1, 4, 16, 32, generator=torch.Generator().manual_seed(0))
    image = _image(pipe, latents)
    # Longitude is periodic: starting from the noise turned by a quarter, the panorama turns
    # by a quarter too, so column 0 is no more an edge than any other.
    turned = _image(pipe, torch.roll(latents, 8, dims=3))
    assert np.abs(np.roll(image, 8 * pipe.vae_scale_factor, axis=1) - turned).max() < 2.0
    # The first and last columns agree as neighbours across any other latent cell border do.
    f = pipe.vae_scale_factor
    seam = np.abs(image[:, 0] - image[:, -1]).mean()
    borders = [np.abs(image[:, c] - image[:, c - 1]).mean() for c in range(f, image.shape[1], f)]
    assert seam <= max(borders), (seam, sorted(borders)[-3:])
    # The same model without the wrapping has an edge there (what the assertions above would catch).
    import diffusers

    plain = diffusers.StableDiffusionPipeline.from_pretrained(with_models / PANORAMA_DIFFUSION.path)
    plain.set_progress_bar_config(disable=True)
    diff = np.abs(
        np.roll(_image(plain, latents), 8 * plain.vae_scale_factor, axis=1)
        - _image(plain, torch.roll(latents, 8, dims=3))
    )
    assert diff.max() > 20.0


def test_missing_model_names_the_folder_and_the_fetch(tmp_path, monkeypatch):
    monkeypatch.setenv(registry.MODELS_DIR_ENV, str(tmp_path))
    with pytest.raises(Pano3DError, match=r"no diffusers pipeline in .*sd-base.*hf download .* --include 'sd-base/\*'"):
        diffusion.generate("a room", 0, 64)


def test_the_job_device_setting_picks_the_device(with_models, tmp_path, monkeypatch):
    monkeypatch.setattr(diffusion, "_cache", ModelCache())
    config = PipelineConfig.model_validate({"device": "cpu", "text": {"backend": "diffusion", "steps": 1}} | DETECT)
    render_prompt(TextRequestInfo(prompt="a hall", seed=0, size=64), tmp_path / "scene", lambda _: None, config)
    assert [key[2] for key in diffusion._cache] == ["cpu"]
    (pipe,) = diffusion._cache.values()
    assert pipe.unet.device.type == "cpu" and pipe.unet.dtype == torch.float32
    if torch.cuda.is_available():
        return  # the refusal is for machines without CUDA
    cuda = config.model_copy(update={"device": "cuda"})
    with pytest.raises(Pano3DError, match=r"device=cuda but torch sees no CUDA device.*device=cpu"):
        render_prompt(TextRequestInfo(prompt="a hall", seed=0, size=64), tmp_path / "other", lambda _: None, cuda)
    assert len(diffusion._cache) == 1


def test_diffusion_needs_a_detecting_segmenter():
    with pytest.raises(ValidationError, match="text.backend=diffusion .* segment.backend to grounded-sam"):
        PipelineConfig.model_validate({"text": {"backend": "diffusion"}})
    assert PipelineConfig.model_validate({"text": {"backend": "diffusion"}} | DETECT).text.backend == "diffusion"
    assert PipelineConfig().text.backend == "procedural"


def test_worker_writes_the_generated_panorama(with_models, tmp_path):
    import cv2

    config = PipelineConfig.model_validate({"text": {"backend": "diffusion", "steps": 2}} | DETECT)
    seen = []
    path = render_prompt(TextRequestInfo(prompt="a kitchen", seed=1, size=64), tmp_path / "scene", seen.append, config)
    rgb = cv2.imread(str(path))
    assert path == tmp_path / "scene" / "panoramas" / "pano.png" and rgb.shape == (64, 128, 3) and not seen


def test_pano3d_models_lists_and_loads_the_diffusion_model(with_models):
    from pipeline.commands.models import model_rows

    (row,) = [r for r in model_rows() if r["stage"] == "text"]
    assert row["backend"] == "diffusion" and row["ok"] and row["status"] == "loads"
    assert row["fetch"] == (
        "hf download archerfmy0831/sd-t2i-360panoimage --include 'sd-base/*' "
        "--local-dir $PANO3D_MODELS_DIR/sd-t2i-360panoimage"
    )
