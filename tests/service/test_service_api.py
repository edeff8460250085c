"""Request validation, errors, health, and the worker's failure paths over real HTTP."""

from __future__ import annotations

import io
import json

import httpx
import numpy as np
import pytest
from PIL import Image
from service_helpers import EXAMPLE, FAST, assert_error, events, example_files, wait_job

from api.cancel import cancel_job
from api.errors import ApiError
from service.jobs import events_key
from service.storage import LocalStorage
from worker.queue import RUN_JOB, make_celery


def png(h: int, w: int) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.full((h, w, 3), 128, np.uint8)).save(buf, "PNG")
    return buf.getvalue()


def mask_files():
    return [("masks", (m.name, m.read_bytes())) for m in sorted((EXAMPLE / "masks" / "pano").glob("*.png"))]


def test_health_ready_docs_and_page(client):
    assert client.get("/healthz").json() == {"status": "ok"}
    ready = client.get("/readyz").json()
    assert ready["status"] == "ready" and ready["checks"]["workers"].endswith("alive")
    assert "segment.grounded-sam" in ready["checks"]["learned_backends"]  # information, ready or not
    assert "/v1/jobs/{job_id}/events" in client.get("/openapi.json").json()["paths"]
    assert client.get("/docs").status_code == 200
    assert "<form" in client.get("/").text


def test_non_image_panorama_is_415(client):
    r = client.post("/v1/jobs", files=[("panorama", ("pano.png", b"this is not an image at all"))] + mask_files())
    assert_error(r, 415, "unsupported_media_type", "panorama is not an image")
    truncated = png(64, 128)[:20]
    r = client.post("/v1/jobs", files=[("panorama", ("pano.png", truncated))] + mask_files())
    assert_error(r, 415, "unsupported_media_type", "damaged or truncated")


@pytest.mark.parametrize(
    "options, words",
    [
        ({"align": {"backendd": "icp"}}, ["align.backendd"]),
        ({"nope": 1}, ["nope"]),
        ({"align": {"backend": "magic"}}, ["magic", "icp"]),
        ({"crops": {"size": 1}}, ["crops.size"]),
    ],
)
def test_bad_options_are_422_with_the_reason(client, options, words):
    r = client.post("/v1/jobs", files=example_files(), data={"options": json.dumps(options)})
    assert_error(r, 422, "invalid_options", *words)


BAD, UNSUPPORTED = "invalid_request", "unsupported_media_type"


@pytest.mark.parametrize(
    "files, data, status, code, words",
    [
        ([("masks", ("a.png", png(64, 128)))], {}, 422, BAD, ["either a panorama"]),
        ([("panorama", ("p.png", png(64, 128))), ("mask", ("a.png", png(64, 128)))], {}, 422, BAD, ["'mask'"]),
        (
            [("panorama", ("p.png", png(64, 128))), ("masks", ("../x.png", png(64, 128)))],
            {},
            422,
            BAD,
            ["<instance>.png"],
        ),
        (
            [("panorama", ("p.png", png(64, 128))), ("masks", ("a.png", b"GIF89a..."))],
            {},
            415,
            UNSUPPORTED,
            ["mask a.png"],
        ),
        ([("panorama", ("p.png", png(64, 128))), ("boxes", ("b.json", b"{not"))], {}, 422, BAD, ["boxes is not valid"]),
        (
            [("panorama", ("p.png", png(64, 128))), ("masks", ("a.png", png(64, 128)))],
            {"options": "[1, 2]"},
            422,
            "invalid_options",
            ["JSON object"],
        ),
        ([("scene", ("s.zip", b"PK not really"))], {}, 422, BAD, ["not a zip"]),
        (
            [("panorama", ("p.png", png(64, 128))), ("masks", ("a.png", png(64, 128))), ("depth", ("d.txt", b"1 2 3"))],
            {},
            415,
            UNSUPPORTED,
            ["depth d.txt", "must be"],
        ),
        (
            [("panorama", ("p.png", png(64, 128))), ("masks", ("a.png", png(64, 128))), ("boxes", ("b.json", b"{}"))],
            {},
            422,
            BAD,
            ["one way"],
        ),
    ],
)
def test_bad_uploads_say_what_to_fix(client, files, data, status, code, words):
    assert_error(client.post("/v1/jobs", files=files, data=data), status, code, *words)


def test_json_body_on_the_upload_endpoint_is_415(client):
    assert_error(client.post("/v1/jobs", json={"prompt": "a bed"}), 415, "unsupported_media_type", "/v1/jobs/text")


def test_unknown_jobs_and_bad_stream_positions(client):
    assert_error(client.get("/v1/jobs/j_000000000000_0000000000"), 404, "not_found")
    assert_error(client.get("/v1/jobs/../../etc/passwd"), 404, "not_found")
    assert_error(client.get("/v1/jobs/nope/files/scene.glb"), 404, "not_found")
    assert_error(client.get("/v1/jobs", params={"cursor": "bogus"}), 422, "invalid_request")
    assert_error(client.get("/v1/jobs", params={"limit": 0}), 422, "invalid_request", "limit")


def test_a_job_the_pipeline_rejects_fails_with_its_message(client):
    # The API checks a boxes field only as JSON; the pipeline finds the box outside the panorama.
    boxes = {"bed_0": [0, 0, 5000, 5000]}
    job = client.post(
        "/v1/jobs", files=example_files(masks=False), data={"boxes": json.dumps(boxes), "options": json.dumps(FAST)}
    ).json()
    assert_error(client.get(f"/v1/jobs/{job['id']}/files/scene.glb"), 404, "not_found")
    final = wait_job(client, job["id"])
    assert final["status"] == "failed" and final["outputs"] == []
    assert final["error"]["code"] == "invalid_input" and final["error"]["retryable"] is False
    assert "outside" in final["error"]["message"]
    assert "work/" not in final["error"]["message"] and "inputs/" not in final["error"]["message"]
    assert_error(client.get(f"/v1/jobs/{job['id']}/files/scene.glb"), 404, "not_found", "failed")


def test_job_errors_and_warnings_name_uploads_not_server_paths(client, settings):
    # A labels JSON whose key is no instance id passes the API's JSON check; the pipeline refuses it.
    label_map = np.zeros((64, 128), np.uint8)
    label_map[10:30, 20:60] = 1
    buf = io.BytesIO()
    Image.fromarray(label_map).save(buf, "PNG")
    job = client.post(
        "/v1/jobs",
        files=[
            ("panorama", ("room.png", png(64, 128))),
            ("label_map", ("ids.png", buf.getvalue())),
            ("labels", ("names.json", b'{"chair": 1}')),
        ],
        data={"options": json.dumps(FAST)},
    ).json()
    final = wait_job(client, job["id"])
    message = final["error"]["message"]
    assert final["status"] == "failed" and final["error"]["code"] == "invalid_input", final["error"]
    assert "names.json" in message, message
    for server_path in (str(settings.data_dir), "work/", "inputs/", "labels.json"):
        assert server_path not in message, message


def test_keep_alive_comments_while_a_job_waits(client, jobs, settings):
    job = jobs.create(jobs.new(kind="panorama", queue="cpu"))  # recorded, never queued
    with client.stream("GET", f"/v1/jobs/{job.id}/events", timeout=httpx.Timeout(5.0, read=5.0)) as r:
        lines = []
        for line in r.iter_lines():
            lines.append(line)
            if sum(1 for x in lines if x.startswith(":")) >= 2:
                break
    assert "event: status" in lines and any(x.startswith(": keep-alive") for x in lines)


def test_an_expired_stream_still_ends_with_the_job(client, jobs, rclient):
    job = jobs.create(jobs.new(kind="panorama", queue="cpu"))
    jobs.transition(job.id, "failed", error={"code": "internal", "message": "test", "retryable": False})
    rclient.delete(events_key(job.id))
    evs = events(client, job.id)
    assert [e.event for e in evs] == ["done"] and json.loads(evs[0].data)["status"] == "failed"


def test_cancel_of_a_job_whose_record_vanished_is_404(jobs, settings):
    """A DELETE reads the job, then the job finishes and its record is deleted (retention,
    or another DELETE) before the cancel runs: the answer is 404, as for any missing job."""
    job = jobs.create(jobs.new(kind="panorama", queue="cpu"))
    jobs.transition(job.id, "running")
    read_by_the_request = jobs.get(job.id)
    jobs.transition(job.id, "succeeded")
    assert jobs.delete(job)
    with pytest.raises(ApiError) as err:
        cancel_job(jobs, LocalStorage(settings.data_dir), read_by_the_request)
    assert (err.value.status, err.value.code) == (404, "not_found") and job.id in err.value.message


def test_worker_honours_cancel_and_attempt_limits(client, jobs, settings):
    producer = make_celery(settings)
    canceled = jobs.create(jobs.new(kind="panorama", queue="cpu"))
    jobs.request_cancel(canceled.id)
    lost = jobs.create(jobs.new(kind="panorama", queue="cpu", attempts=settings.max_attempts))
    for job in (canceled, lost):
        producer.send_task(RUN_JOB, args=[job.id], queue="cpu")
    assert wait_job(client, canceled.id)["status"] == "canceled"
    final = wait_job(client, lost.id)
    assert final["status"] == "failed" and final["error"]["code"] == "worker_lost"
    assert final["attempts"] == settings.max_attempts + 1
