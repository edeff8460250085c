"""The OpenAPI document tells the truth, and options are bounded.

Against a real `pano3d serve` (API, worker, its embedded Redis) with an API key and no
rate limit: numeric options out of their documented range are refused before anything
is stored, the schema shows every bound and constraint the API enforces, error answers
are documented as the JSON they are, a 405 names every method of the path, and a
bounded, seeded schemathesis run finds no server error and no answer outside the schema.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest
from service_helpers import FAST, REPO, assert_error, example_files, service_env, wait_job, wait_ready

from api.keys import hash_line, new_key
from pipeline.config import MAX_OBJECT_GAUSSIANS, MAX_SCENE_GAUSSIANS, config_from_dict
from worker.processes import spawn, stop
from worker.redis_server import free_port

PROMPT = "a bedroom with a double bed"
ST = Path(sys.executable).with_name("st")
#: Test cases per operation and phase, and the seed that makes the run repeatable.
EXAMPLES = 30
SEED = 25


@dataclass
class Keyed:
    base: str
    client: httpx.Client  # sends the key


@pytest.fixture(scope="module")
def keyed(tmp_path_factory) -> Iterator[Keyed]:
    """`pano3d serve` with one API key and the rate limit off (a fuzzer sends hundreds of
    requests); a stream read after a finished job's last event waits one keep-alive, short here."""
    root = tmp_path_factory.mktemp("schema")
    key = new_key()
    (root / "keys.txt").write_text(hash_line(key, "schema") + "\n")
    port = free_port()
    log = open(root / "serve.log", "wb")
    proc = spawn(
        [
            sys.executable,
            "-m",
            "pipeline.cli",
            "serve",
            "--port",
            str(port),
            "--data-dir",
            str(root / "data"),
            "--keys-file",
            str(root / "keys.txt"),
            "--log-level",
            "warning",
        ],
        env=service_env() | {"PANO3D_RATE_LIMIT": "0", "PANO3D_SSE_KEEPALIVE": "0.5"},
        cwd=REPO,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    base = f"http://127.0.0.1:{port}"
    try:
        wait_ready(base, proc)
        with httpx.Client(base_url=base, headers={"Authorization": f"Bearer {key}"}, timeout=30.0) as client:
            yield Keyed(base, client)
    finally:
        stop(proc, [(signal.SIGTERM, 30.0)])
        log.close()


@pytest.fixture(scope="module")
def openapi(keyed) -> dict:
    r = keyed.client.get("/openapi.json")
    assert r.status_code == 200
    return r.json()


# --- bounded options -------------------------------------------------------------------

OUT_OF_RANGE = [
    ({"seed": -1}, "seed"),
    ({"export": {"max_object_gaussians": 2e7}}, "export.max_object_gaussians"),  # as the issue sent it
    ({"export": {"object_gaussians_per_pixel": 1e9}}, "export.object_gaussians_per_pixel"),
    ({"export": {"max_scene_gaussians": MAX_SCENE_GAUSSIANS + 1}}, "export.max_scene_gaussians"),
    ({"inputs": {"max_instances": 100_000}}, "inputs.max_instances"),
    ({"physics": {"max_move": 1e6}}, "physics.max_move"),
]


@pytest.mark.parametrize("options, key", OUT_OF_RANGE)
def test_an_option_out_of_range_is_refused_naming_it(keyed, options, key):
    r = keyed.client.post("/v1/jobs/text", json={"prompt": PROMPT, "options": options})
    assert_error(r, 422, "invalid_options", key)
    r = keyed.client.post("/v1/jobs", files=example_files(), data={"options": json.dumps(options)})
    assert_error(r, 422, "invalid_options", key)
    assert keyed.client.get("/v1/jobs").json()["jobs"] == []  # nothing was queued


def test_the_bounds_leave_room_for_real_use():
    # The largest values are accepted: the bounds refuse only what no room needs.
    config = config_from_dict(
        {
            "seed": 2**31 - 1,
            "export": {"max_object_gaussians": MAX_OBJECT_GAUSSIANS, "max_scene_gaussians": MAX_SCENE_GAUSSIANS},
        }
    )
    assert config.export.max_object_gaussians == MAX_OBJECT_GAUSSIANS
    config_from_dict(FAST)  # what the service tests and bench/api_bench.py submit


# --- the schema ------------------------------------------------------------------------


def _resolve(doc: dict, node: dict) -> dict:
    while "$ref" in node:
        node = doc["components"]["schemas"][node["$ref"].rsplit("/", 1)[-1]]
    return node


def _numbers(doc: dict, schema: dict, prefix: str = "") -> Iterator[tuple[str, dict]]:
    """(dotted key, schema) of every numeric option under `schema`."""
    for name, prop in _resolve(doc, schema)["properties"].items():
        prop = _resolve(doc, prop)
        kinds = [prop] + prop.get("anyOf", [])
        numeric = [k for k in kinds if k.get("type") in ("integer", "number")]
        if numeric:
            yield prefix + name, numeric[0]
        elif "properties" in prop:
            yield from _numbers(doc, prop, f"{prefix}{name}.")


def test_the_schema_shows_every_option_with_its_bounds(openapi):
    text = _resolve(openapi, openapi["components"]["schemas"]["TextJobRequest"])
    options = text["properties"]["options"]
    form = openapi["paths"]["/v1/jobs"]["post"]["requestBody"]["content"]["multipart/form-data"]
    assert options["$ref"] == form["schema"]["properties"]["options"]["$ref"] == "#/components/schemas/JobOptions"
    assert form["encoding"]["options"]["contentType"] == "application/json"
    numbers = dict(_numbers(openapi, options))
    assert len(numbers) > 30 and "export.max_object_gaussians" in numbers and "seed" in numbers
    for key, schema in numbers.items():
        assert {"minimum", "exclusiveMinimum"} & set(schema), f"{key} has no lower bound"
        assert {"maximum", "exclusiveMaximum"} & set(schema), f"{key} has no upper bound"
    assert numbers["seed"]["minimum"] == 0
    assert numbers["export.max_object_gaussians"]["maximum"] == MAX_OBJECT_GAUSSIANS
    generate = _resolve(openapi, _resolve(openapi, options)["properties"]["generate"])
    assert not {"library", "cache_dir"} & set(generate["properties"])  # the server's paths are not options


def _parameter(openapi: dict, path: str, method: str, name: str) -> dict:
    return next(p for p in openapi["paths"][path][method]["parameters"] if p["name"].lower() == name)


def test_the_schema_states_what_the_api_enforces(keyed, openapi):
    cursor = _parameter(openapi, "/v1/jobs", "get", "cursor")["schema"]
    pattern = next(s["pattern"] for s in cursor["anyOf"] if s.get("type") == "string")
    for bad in ("", "bogus"):
        assert not re.match(pattern, bad)
        assert_error(keyed.client.get("/v1/jobs", params={"cursor": bad}), 422, "invalid_request", "cursor")
    key = _parameter(openapi, "/v1/jobs/text", "post", "idempotency-key")["schema"]
    assert key["maxLength"] == 255 and not re.match(key["pattern"], "two words")
    r = keyed.client.post("/v1/jobs/text", json={"prompt": PROMPT}, headers={"Idempotency-Key": "two words"})
    assert_error(r, 400, "invalid_idempotency_key")
    post = openapi["paths"]["/v1/jobs"]["post"]
    assert (
        "415" in post["responses"]
        and "image/png" in post["requestBody"]["content"]["multipart/form-data"]["encoding"]["panorama"]["contentType"]
    )
    r = keyed.client.post(
        "/v1/jobs",
        files={"panorama": ("p.png", b"not an image at all")},
        data={"boxes": json.dumps({"bed": [0, 0, 10, 10]})},
    )
    assert_error(r, 415, "unsupported_media_type")


def test_event_stream_errors_are_documented_as_the_json_they_are(keyed, openapi):
    responses = openapi["paths"]["/v1/jobs/{job_id}/events"]["get"]["responses"]
    assert list(responses["200"]["content"]) == ["text/event-stream"]
    for status in ("401", "404", "422", "429", "503"):
        assert list(responses[status]["content"]) == ["application/json"], status
    r = keyed.client.get("/v1/jobs/j_000000000000_0000000000/events")
    assert_error(r, 404, "not_found")
    assert r.headers["content-type"] == "application/json"


def test_the_stream_position_is_documented_as_checked(keyed, openapi):
    job = keyed.client.post("/v1/jobs/text", json={"prompt": PROMPT, "size": 128, "options": FAST}).json()
    for name in ("last-event-id", "after"):
        schema = _parameter(openapi, "/v1/jobs/{job_id}/events", "get", name)["schema"]
        assert schema["type"] == "string"  # a header or query carries no JSON null
        for position in ("1700000000000-0", "", "null", "abc", "1-2-3"):
            assert bool(re.match(schema["pattern"], position)) == (position in ("1700000000000-0", "")), position
    r = keyed.client.get(f"/v1/jobs/{job['id']}/events", params={"after": "abc"})
    assert_error(r, 422, "invalid_request", "after")
    r = keyed.client.get(f"/v1/jobs/{job['id']}/events", headers={"Last-Event-ID": "null"})
    assert_error(r, 422, "invalid_request", "Last-Event-ID")
    assert wait_job(keyed.client, job["id"])["status"] == "succeeded"


def test_a_405_allows_every_method_of_the_path(keyed, openapi):
    for path, methods in openapi["paths"].items():
        url = re.sub(r"\{[^}]+\}", "x", path)
        r = keyed.client.request("OPTIONS", url)
        assert_error(r, 405, "method_not_allowed")
        allowed = {m.strip() for m in r.headers["allow"].split(",")}
        assert {m.upper() for m in methods} <= allowed <= {m.upper() for m in methods} | {"HEAD"}, (path, allowed)
    for url in ("/v1/jobs/x/files/scene.glb", "/static/app/app.js"):  # HEAD too; a static file
        r = keyed.client.request("PATCH", url)
        assert r.status_code == 405 and {m.strip() for m in r.headers["allow"].split(",")} == {"GET", "HEAD"}, url


# --- schemathesis ----------------------------------------------------------------------


@pytest.mark.skipif(not ST.exists(), reason="schemathesis is not installed (pip install -e '.[dev]')")
def test_schemathesis_finds_no_server_error_and_no_schema_violation(keyed, tmp_path):
    """Every operation, every check (tests/service/schemathesis.toml says which one is off
    where and why, and which operations get the real job submitted here), EXAMPLES cases
    per operation and phase, a fixed seed."""
    r = keyed.client.post("/v1/jobs/text", json={"prompt": PROMPT, "size": 128, "options": FAST})
    assert r.status_code == 202, r.text
    job = wait_job(keyed.client, r.json()["id"])
    assert job["status"] == "succeeded" and "scene.glb" in {o["name"] for o in job["outputs"]}, job
    key = keyed.client.headers["Authorization"]
    cmd = [
        str(ST),
        "--no-color",
        "--config-file",
        str(Path(__file__).with_name("schemathesis.toml")),
        "run",
        keyed.base + "/openapi.json",
        "--header",
        f"Authorization: {key}",
        "--max-examples",
        str(EXAMPLES),
        "--seed",
        str(SEED),
        "--phases",
        "examples,coverage,fuzzing",
        "--workers",
        "1",
        "--request-timeout",
        "30",
        "--output-truncate",
        "false",
    ]
    r = subprocess.run(
        cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path, env=service_env() | {"SCHEMA_JOB_ID": job["id"]}
    )
    out = r.stdout + r.stderr
    assert r.returncode == 0, out[-20000:]
    operations = sum(len(ops) for ops in keyed.client.get("/openapi.json").json()["paths"].values())
    assert f"Tested: {operations}" in out, out[-3000:]
