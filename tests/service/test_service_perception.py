"""A panorama with no masks and no boxes, over real HTTP: refused before queueing when
no segmenter can find the objects (the message names the fields and the backend that
would), accepted and run to the end by a real worker when the job selects
`segment.backend=grounded-sam` and the server's $PANO3D_MODELS_DIR holds its models
(tiny random-initialised ones here: the objects are nonsense, the job and files real)."""

from __future__ import annotations

import json
import sys
from collections.abc import Iterator

import httpx
import pytest

pytest.importorskip("transformers", reason="grounded-sam needs the `models` extra (transformers)")

from service_helpers import FAST, REPO, assert_error, example_files, models_server, wait_job

sys.path.insert(0, str(REPO / "tests"))  # the tiny models' helpers, shared with tests/test_perception.py
from perception_helpers import save_perception_models

from pipeline import registry

#: A job that lets grounded-sam find the objects on small tiles, keeping two.
DETECT = FAST | {
    "segment": {"backend": "grounded-sam", "tile_size": 128},
    "inputs": {"max_instances": 2, "min_mask_pixels": 16},
}


@pytest.fixture(scope="module")
def models_client(tmp_path_factory) -> Iterator[httpx.Client]:
    """A client of `pano3d serve` (embedded Redis, one worker) whose models folder holds the tiny models."""
    root = tmp_path_factory.mktemp("perception-service")
    with models_server(root, save_perception_models(root / "models")) as c:
        yield c


def test_readyz_shows_the_learned_backends_the_server_can_run(models_client, client):
    learned = models_client.get("/readyz").json()["checks"]["learned_backends"]
    assert "segment.grounded-sam ready" in learned and "depth.depth-anything ready" in learned
    if not registry.get("segment", "grounded-sam").available().ok:  # the shared server's models folder
        assert (
            "segment.grounded-sam not ready (missing weights"
            in client.get("/readyz").json()["checks"]["learned_backends"]
        )


def test_no_instances_and_no_detector_is_refused_naming_the_fields_and_the_backend(models_client):
    r = models_client.post("/v1/jobs", files=example_files(masks=False), data={"options": json.dumps(FAST)})
    assert_error(r, 422, "no_instances", "masks", "label_map", "coco", "boxes", '"backend": "grounded-sam"')
    assert models_client.get("/v1/jobs").json().get("jobs", []) == []  # nothing was queued


def test_a_detector_without_its_models_is_refused_before_queueing(client):
    if registry.get("segment", "grounded-sam").available().ok:
        pytest.skip("this machine's models folder holds the grounded-sam models")
    r = client.post("/v1/jobs", files=example_files(masks=False), data={"options": json.dumps(DETECT)})
    assert_error(r, 422, "no_instances", "grounded-sam", "cannot run on this server", "missing weights", "masks")


def test_with_the_models_a_panorama_alone_is_accepted_and_the_job_completes(models_client):
    r = models_client.post("/v1/jobs", files=example_files(masks=False), data={"options": json.dumps(DETECT)})
    assert r.status_code == 202, r.text
    job = wait_job(models_client, r.json()["id"])
    assert job["status"] == "succeeded", job
    names = [o["name"] for o in job["objects"]]
    assert 1 <= len(names) <= 2 and all(n.rpartition("_")[2].isdigit() for n in names), names
    assert models_client.get(f"/v1/jobs/{job['id']}/files/scene.glb").status_code == 200
