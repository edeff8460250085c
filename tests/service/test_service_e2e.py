"""End to end over real HTTP: submit the example room, follow its events, download.

Twice: on the session's `pano3d serve` (local storage, no keys) and on the
deployment-shaped service (S3 storage on a moto server, an API key, downloads by
307 redirect to presigned URLs, which the client follows).
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from urllib.parse import parse_qs, urlsplit

import httpx
import numpy as np
import pytest
import trimesh
from deployment import BUCKET
from PIL import Image
from service_helpers import EXAMPLE, FAST, events, example_files, wait_job

from service.storage import Storage, make_storage

STAGES = ["segment", "depth", "crops", "generate", "align", "refine", "physics", "background", "compose", "export"]


@dataclass
class Stack:
    client: httpx.Client
    s3: bool
    storage: Storage


@pytest.fixture(scope="module", params=["local", "s3"])
def stack(request) -> Iterator[Stack]:
    if request.param == "local":
        yield Stack(request.getfixturevalue("client"), False, make_storage(request.getfixturevalue("settings")))
        return
    deployment = request.getfixturevalue("deployment")
    with deployment.client("s3", follow_redirects=True) as c:
        yield Stack(c, True, make_storage(deployment.settings))


@pytest.fixture(scope="module")
def finished(stack):
    """(submitted job, its full event list) of one example-scene run."""
    client = stack.client
    r = client.post("/v1/jobs", files=example_files(), data={"options": json.dumps(FAST)})
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["status"] == "queued" and r.headers["location"] == job["urls"]["self"]
    return job, events(client, job["id"])


def test_events_arrive_in_order_and_end_with_the_job(finished):
    job, evs = finished
    assert [e.event for e in evs[:2]] == ["status", "status"]
    assert [json.loads(e.data)["status"] for e in evs[:2]] == ["queued", "running"]
    ids = [tuple(map(int, e.id.split("-"))) for e in evs]
    assert ids == sorted(ids) and len(set(ids)) == len(ids)
    progress = [json.loads(e.data) for e in evs if e.event == "progress"]
    fractions = [p["fraction"] for p in progress]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    started = [p["stage"] for p in progress if p["status"] == "started"]
    assert started == STAGES
    final = json.loads(evs[-1].data)
    assert evs[-1].event == "done" and final["id"] == job["id"] and final["status"] == "succeeded"
    assert final["progress"] == 1.0 and final["attempts"] == 1 and final["finished_at"]
    assert [s["name"] for s in final["stages"]] == STAGES
    assert all(s["status"] == "finished" and s["seconds"] is not None for s in final["stages"])
    names = sorted(m.stem for m in (EXAMPLE / "masks" / "pano").glob("*.png"))
    assert sorted(o["name"] for o in final["objects"]) == names
    assert all(o["status"] == "placed" and o["source"] for o in final["objects"])
    # Each object says what it stands on, or why it is doubtful (issue 26's diagnostics).
    assert all(isinstance(o["warnings"], list) and (o["support"] or o["warnings"]) for o in final["objects"])
    assert isinstance(final["warnings"], list)
    assert final["frame"]["units"] == "metres" and final["frame"]["ply_axes"] == "y-up"


def test_job_object_matches_the_terminal_event(stack, finished):
    job, evs = finished
    client = stack.client
    assert client.get(f"/v1/jobs/{job['id']}").json() == json.loads(evs[-1].data)


def test_reconnect_with_last_event_id_continues_without_gaps(stack, finished):
    job, evs = finished
    client = stack.client
    for cut in (1, len(evs) // 2, len(evs) - 2):
        rest = events(client, job["id"], last_event_id=evs[cut - 1].id)
        assert [e.id for e in evs[:cut] + rest] == [e.id for e in evs]
    # The `after` query parameter does the same for clients that cannot set headers.
    r = client.get(f"/v1/jobs/{job['id']}/events", params={"after": evs[-2].id})
    assert r.text.count("event: done") == 1 and f"id: {evs[-1].id}" in r.text
    # After the terminal event there is nothing more: the stream ends at once.
    r = client.get(f"/v1/jobs/{job['id']}/events", headers={"Last-Event-ID": evs[-1].id})
    assert r.status_code == 200 and "event:" not in r.text


def test_scene_glb_downloads_and_parses(stack, finished):
    job, evs = finished
    client = stack.client
    final = json.loads(evs[-1].data)
    entry = next(o for o in final["outputs"] if o["name"] == "scene.glb")
    r = client.get(entry["url"])
    assert r.status_code == 200 and r.headers["content-type"] == "model/gltf-binary"
    assert int(r.headers["content-length"]) == len(r.content) == entry["size"]
    assert hashlib.sha256(r.content).hexdigest() == entry["sha256"]
    scene = trimesh.load(io.BytesIO(r.content), file_type="glb")
    assert isinstance(scene, trimesh.Scene) and len(scene.geometry) >= len(final["objects"])
    assert {o["name"] for o in final["objects"]} <= set(scene.graph.nodes)


def test_scene_zip_holds_every_output_and_is_made_on_request(stack, finished):
    job, evs = finished
    client = stack.client
    outputs = {o["name"]: o for o in json.loads(evs[-1].data)["outputs"]}
    assert {"scene.glb", "scene.ply", "transforms.json"} <= set(outputs) and "scene.zip" not in outputs
    assert any(n.startswith("objects/") and n.endswith(".glb") for n in outputs)
    stored = {i.key.rsplit("/outputs/", 1)[-1] for i in stack.storage.list(f"jobs/{job['id']}/outputs/")}
    assert "scene.zip" not in stored  # no zip until one is asked for
    r = client.get(f"/v1/jobs/{job['id']}/files/scene.zip")
    assert r.status_code == 200 and r.headers["content-type"] == "application/zip"
    with zipfile.ZipFile(io.BytesIO(r.content)) as zf:
        assert sorted(zf.namelist()) == sorted(outputs)
        for name in zf.namelist():
            assert hashlib.sha256(zf.read(name)).hexdigest() == outputs[name]["sha256"]
    again = client.get(f"/v1/jobs/{job['id']}/files/scene.zip", headers={"Range": "bytes=0-9"})
    assert again.status_code == 206 and again.content == r.content[:10]  # the same zip, kept


def test_range_requests(stack, finished):
    job, _ = finished
    client = stack.client
    url = f"/v1/jobs/{job['id']}/files/scene.ply"
    whole = client.get(url).content
    r = client.get(url, headers={"Range": "bytes=10-99"})
    assert r.status_code == 206 and r.content == whole[10:100]
    assert r.headers["content-range"] == f"bytes 10-99/{len(whole)}" and r.headers["content-length"] == "90"
    assert client.get(url, headers={"Range": "bytes=-16"}).content == whole[-16:]
    assert client.get(url, headers={"Range": f"bytes={len(whole) - 5}-"}).content == whole[-5:]
    r = client.get(url, headers={"Range": f"bytes={len(whole)}-"})
    assert r.status_code == 416
    if stack.s3:
        return  # past this point S3 (here moto) answers for itself, in its own XML
    assert r.headers["content-range"] == f"bytes */{len(whole)}" and r.json()["code"] == "range_not_satisfiable"
    # If-Range with another version's ETag: the whole file.
    r = client.get(url, headers={"Range": "bytes=0-9", "If-Range": '"other"'})
    assert r.status_code == 200 and r.content == whole


def test_etag_head_and_not_modified(stack, finished):
    job, _ = finished
    client = stack.client
    url = f"/v1/jobs/{job['id']}/files/transforms.json"
    r = client.get(url)
    assert r.headers["content-type"] == "application/json" and r.headers["accept-ranges"] == "bytes"
    json.loads(r.content)
    head = client.head(url)
    assert head.status_code == 200 and head.content == b""
    assert head.headers["content-length"] == str(len(r.content)) and head.headers["etag"] == r.headers["etag"]
    assert client.get(url, headers={"If-None-Match": r.headers["etag"]}).status_code == 304


def test_unknown_file_names_list_the_existing_ones(stack, finished):
    job, _ = finished
    client = stack.client
    for name in ("nope.glb", "..%2Finputs%2Fpanorama.png", "%2E%2E/%2E%2E/inputs/panorama.png"):
        r = client.get(f"/v1/jobs/{job['id']}/files/{name}")
        assert r.status_code == 404 and r.json()["code"] == "not_found"
    assert "scene.glb" in client.get(f"/v1/jobs/{job['id']}/files/nope.glb").json()["message"]


def test_listing_pages_newest_first(stack, finished):
    job, _ = finished
    client = stack.client
    first = client.get("/v1/jobs", params={"limit": 1}).json()
    assert len(first["jobs"]) == 1
    seen, cursor = [], None
    while True:
        page = client.get("/v1/jobs", params={"limit": 2, **({"cursor": cursor} if cursor else {})}).json()
        seen += [j["id"] for j in page["jobs"]]
        cursor = page["next_cursor"]
        if cursor is None:
            break
    assert job["id"] in seen and seen == sorted(seen, reverse=True) and len(set(seen)) == len(seen)


def test_metrics_count_the_job_and_its_stages(stack, finished):
    text = stack.client.get("/metrics").text
    assert 'pano3d_jobs{status="succeeded"}' in text and 'pano3d_queue_depth{queue="cpu"}' in text
    assert 'pano3d_stage_seconds_count{stage="align"}' in text
    assert int(text.split("\npano3d_workers ")[1].split()[0]) >= 1


def test_downloads_redirect_to_presigned_urls_of_the_public_endpoint(stack, finished, request):
    if not stack.s3:
        pytest.skip("local files are streamed by the API itself")
    deployment = request.getfixturevalue("deployment")
    job, evs = finished
    entry = next(o for o in json.loads(evs[-1].data)["outputs"] if o["name"] == "scene.glb")
    r = stack.client.get(entry["url"], follow_redirects=False)
    assert r.status_code == 307
    location = urlsplit(r.headers["location"])
    public = urlsplit(deployment.settings.s3_public_endpoint_url)
    assert (location.scheme, location.netloc) == (public.scheme, public.netloc)  # not the internal endpoint
    assert location.path == f"/{BUCKET}/jobs/{job['id']}/outputs/scene.glb"  # path-style addressing
    query = parse_qs(location.query)
    assert query["X-Amz-Expires"] == [str(deployment.settings.s3_presign_seconds)] and query["X-Amz-Signature"]
    assert query["response-content-disposition"] == ['attachment; filename="scene.glb"']
    # The redirect target needs no API key: the signature is the authorisation.
    direct = httpx.get(r.headers["location"])
    assert direct.status_code == 200 and hashlib.sha256(direct.content).hexdigest() == entry["sha256"]


def test_box_prompts_sent_as_a_text_field(client):
    from pipeline.io.boxes import mask_box

    masks = sorted((EXAMPLE / "masks" / "pano").glob("*.png"))
    boxes = {m.stem: list(mask_box(np.asarray(Image.open(m)) > 127)) for m in masks}
    r = client.post(
        "/v1/jobs", files=example_files(masks=False), data={"boxes": json.dumps(boxes), "options": json.dumps(FAST)}
    )
    assert r.status_code == 202, r.text
    assert sorted(i["slot"] for i in r.json()["inputs"]) == ["boxes", "depth", "panorama"]
    final = wait_job(client, r.json()["id"])
    assert final["status"] == "succeeded", final["error"]
    assert sorted(o["name"] for o in final["objects"]) == sorted(boxes)
