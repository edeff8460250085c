"""A text job with `text.backend=diffusion` over real HTTP, run to the end by a real
worker whose $PANO3D_MODELS_DIR holds tiny random-initialised models (the diffusion
pipeline of `generation_helpers`, the detector and SAM of `perception_helpers`): the
panorama is noise and its objects nonsense, the job and its files real."""

from __future__ import annotations

import io
import sys
from collections.abc import Iterator

import httpx
import numpy as np
import pytest

pytest.importorskip("diffusers", reason="text.backend=diffusion needs the `models` extra (diffusers)")

from PIL import Image
from service_helpers import FAST, REPO, assert_error, models_server, wait_job

sys.path.insert(0, str(REPO / "tests"))  # the tiny models' helpers, shared with the library's tests
from generation_helpers import save_panorama_diffusion
from perception_helpers import save_perception_models

from pipeline import registry
from pipeline.backends import PANORAMA_DIFFUSION

DIFFUSION = FAST | {
    "text": {"backend": "diffusion", "steps": 2},
    "segment": {"backend": "grounded-sam", "tile_size": 128},
    "inputs": {"max_instances": 2, "min_mask_pixels": 16},
}


@pytest.fixture(scope="module")
def models_client(tmp_path_factory) -> Iterator[httpx.Client]:
    root = tmp_path_factory.mktemp("diffusion-service")
    models = save_perception_models(root / "models")
    save_panorama_diffusion(models / PANORAMA_DIFFUSION.path)
    with models_server(root, models) as c:
        yield c


def test_diffusion_without_a_detector_is_refused(models_client):
    body = {"prompt": "a bedroom", "options": FAST | {"text": {"backend": "diffusion"}}}
    assert_error(models_client.post("/v1/jobs/text", json=body), 422, "invalid_options", "segment.backend")


def test_a_diffusion_text_job_completes_with_a_2_to_1_seamless_panorama(models_client):
    # Any prompt: the procedural generator's vocabulary does not limit a diffusion model.
    body = {"prompt": "a cave of crystal shelves", "seed": 5, "size": 128, "options": DIFFUSION}
    r = models_client.post("/v1/jobs/text", json=body)
    assert r.status_code == 202, r.text
    job = wait_job(models_client, r.json()["id"])
    assert job["status"] == "succeeded", job["error"]
    assert models_client.get(f"/v1/jobs/{job['id']}/files/scene.glb").status_code == 200
    r = models_client.get(f"/v1/jobs/{job['id']}/files/panorama.png")
    assert r.status_code == 200
    rgb = np.asarray(Image.open(io.BytesIO(r.content)).convert("RGB")).astype(float)
    assert rgb.shape == (128, 256, 3) and rgb.std() > 1
    # Seam-continuous: the first and last columns differ as neighbours across a latent cell border do.
    seam = np.abs(rgb[:, 0] - rgb[:, -1]).mean()
    assert seam <= max(np.abs(rgb[:, c] - rgb[:, c - 1]).mean() for c in range(4, 256, 4))


def test_diffusion_without_its_model_is_refused_before_queueing(client):
    if registry.weight_path(PANORAMA_DIFFUSION).exists():
        pytest.skip("this machine's models folder holds a diffusion model")
    body = {"prompt": "a bedroom", "options": DIFFUSION}
    assert_error(client.post("/v1/jobs/text", json=body), 422, "invalid_options", "diffusion", "not installed")
