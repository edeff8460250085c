"""Files a user can manage: deleting a finished job frees its bytes, the retention
sweeper removes expired jobs, and a key's storage quota refuses uploads past it (its
counter follows every change of a job's files, and the sweeper corrects it)."""

from __future__ import annotations

import json
import secrets
import signal
import subprocess
import sys
import time
from datetime import UTC, datetime, timedelta
from pathlib import Path

import httpx
import pytest
import redis
from deployment import wait_for
from service_helpers import FAST, REPO, assert_error, example_files, wait_job

from service.jobs import ADMITTED, QUOTA, JobStore, now_iso, stored_key
from service.schemas import InputFile, OutputFile, TextRequestInfo, job_urls
from service.settings import Settings
from service.storage import LocalStorage, job_key
from worker.processes import spawn, stop
from worker.queue import make_celery
from worker.redis_server import EmbeddedRedis, free_port
from worker.retention import sweep_expired
from worker.sweeper import Sweeper


def folder_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def test_deleting_a_finished_job_frees_its_bytes(client, settings):
    r = client.post("/v1/jobs", files=example_files(), data={"options": json.dumps(FAST)})
    assert r.status_code == 202, r.text
    job = wait_job(client, r.json()["id"])
    assert job["status"] == "succeeded"
    folder = settings.storage_dir / "jobs" / job["id"]
    before = folder_bytes(folder)
    assert before >= sum(o["size"] for o in job["outputs"]) > 0
    r = client.delete(f"/v1/jobs/{job['id']}")
    assert r.status_code == 204, r.text
    assert not folder.exists() and folder_bytes(settings.storage_dir / "jobs") >= 0
    assert client.get(f"/v1/jobs/{job['id']}").status_code == 404
    assert client.get(job["outputs"][0]["url"]).status_code == 404
    assert job["id"] not in [j["id"] for j in client.get("/v1/jobs", params={"limit": 100}).json()["jobs"]]
    print(f"deleting job {job['id']} freed {before} bytes")


@pytest.fixture
def private(tmp_path):
    """Its own Redis and storage: retention must not reach the session service's jobs."""
    server = EmbeddedRedis(tmp_path / "redis", persistent=False)
    url = server.start()
    client = redis.Redis.from_url(url)
    try:
        yield Settings(redis_url=url, data_dir=tmp_path / "data"), client
    finally:
        client.close()
        server.stop()


def _stamp(seconds_ago: float) -> str:
    return (datetime.now(UTC) - timedelta(seconds=seconds_ago)).isoformat().replace("+00:00", "Z")


def _finished(jobs: JobStore, storage: LocalStorage, ended_ago: float, status: str = "succeeded") -> str:
    """A job that was created a second before it ended `ended_ago` seconds ago (its id too)."""
    created = time.time() - ended_ago - 1
    job_id = f"j_{int(created * 1000):012x}_{secrets.token_hex(5)}"
    job = jobs.new(kind="text", queue="cpu", text=TextRequestInfo(prompt="a bed", seed=0, size=128))
    job = jobs.create(
        job.model_copy(update={"id": job_id, "urls": job_urls(job_id), "created_at": _stamp(ended_ago + 1)})
    )
    storage.put(job_key(job.id, "outputs", "scene.glb"), b"x" * 1000)
    ended = _stamp(ended_ago)
    jobs.transition(job.id, "running")
    if status != "running":
        jobs.transition(job.id, status, finished_at=ended)
    return job.id


def test_the_sweeper_removes_jobs_past_their_retention(private):
    settings, client = private
    settings = settings.model_copy(update={"retention": 60, "lease_ttl": 1.0})
    jobs, storage = JobStore(client), LocalStorage(settings.storage_dir)
    old = _finished(jobs, storage, ended_ago=120)
    old_failed = _finished(jobs, storage, ended_ago=90, status="failed")
    recent = _finished(jobs, storage, ended_ago=5)
    running = _finished(jobs, storage, ended_ago=100, status="running")  # long-running: kept
    sweeper = Sweeper(settings, make_celery(settings))
    sweeper.start()
    try:
        wait_for(lambda: jobs.get(old) is None and jobs.get(old_failed) is None, 10, "the sweeper removing old jobs")
    finally:
        sweeper.stop()
    assert not (settings.storage_dir / "jobs" / old).exists()
    assert not (settings.storage_dir / "jobs" / old_failed).exists()
    assert jobs.get(recent).status == "succeeded" and (settings.storage_dir / "jobs" / recent).is_dir()
    assert jobs.get(running).status in ("running", "queued")  # (the sweeper requeues it: it has no lease)
    assert sorted(j.id for j in jobs.list(10)[0]) == sorted([recent, running])


def test_retention_counts_from_the_end_of_a_job(private):
    settings, client = private
    jobs, storage = JobStore(client), LocalStorage(settings.storage_dir)
    job = _finished(jobs, storage, ended_ago=30)  # created 31 s ago
    assert sweep_expired(jobs, storage, 60) == []  # ended 30 s ago: kept for 30 s more
    assert sweep_expired(jobs, storage, 0) == []  # 0: kept until deleted
    assert sweep_expired(jobs, storage, 30.5) == []  # created before the cut-off, ended after it
    assert sweep_expired(jobs, storage, 20) == [job]
    assert jobs.get(job) is None and storage.list(f"jobs/{job}/") == []


@pytest.fixture
def small_quota(tmp_path):
    """(client, job store) of `pano3d serve --api-only` (no worker: jobs stay queued) with a
    quota of 1.5 uploads; the store plays the worker where a test needs a job to end."""
    server = EmbeddedRedis(tmp_path / "redis", persistent=False)
    url = server.start()
    upload = sum(len(data) for _, (_, data) in example_files())
    settings = Settings(redis_url=url, data_dir=tmp_path / "data", quota_bytes=int(upload * 1.5))
    port = free_port()
    log = open(tmp_path / "api.log", "wb")
    proc = spawn(
        [
            sys.executable,
            "-m",
            "pipeline.cli",
            "serve",
            "--api-only",
            "--port",
            str(port),
            "--redis-url",
            url,
            "--data-dir",
            str(settings.data_dir),
            "--log-level",
            "warning",
        ],
        env={**settings.to_env(), "PATH": "/usr/bin:/bin", "PANO3D_ALLOW_ROOT": "1"},
        cwd=REPO,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    base = f"http://127.0.0.1:{port}"
    try:

        def up() -> bool:
            try:
                return httpx.get(base + "/healthz", timeout=2).status_code == 200
            except httpx.TransportError:
                return proc.poll() is not None and pytest.fail((tmp_path / "api.log").read_text())

        wait_for(up, 60, "the API starting")
        with httpx.Client(base_url=base, timeout=30) as c, redis.Redis.from_url(url) as r:
            yield c, JobStore(r)
    finally:
        stop(proc, [(signal.SIGTERM, 10.0)])
        log.close()
        server.stop()


def test_a_key_past_its_storage_quota_gets_a_clear_error(small_quota):
    c, _ = small_quota
    first = c.post("/v1/jobs", files=example_files(), data={"options": json.dumps(FAST)})
    assert first.status_code == 202, first.text
    message = assert_error(
        c.post("/v1/jobs", files=example_files()),
        413,
        "quota_exceeded",
        "quota",
        "DELETE /v1/jobs/{id}",
        "PANO3D_RETENTION",
    )
    assert "GiB" in message
    # A canceled job's files are deleted, and so they count no more.
    assert c.delete(f"/v1/jobs/{first.json()['id']}").status_code == 200
    assert c.post("/v1/jobs", files=example_files()).status_code == 202


def _succeed(jobs: JobStore, job_id: str, output_bytes: int) -> None:
    """What a worker does to a job that ends well: running, then succeeded with its outputs."""
    jobs.transition(job_id, "running")
    output = OutputFile(
        name="scene.glb", size=output_bytes, sha256="0" * 64, content_type="model/gltf-binary", url="/x"
    )
    jobs.transition(job_id, "succeeded", finished_at=now_iso(), outputs=[output])


def test_deleting_a_finished_job_gives_its_bytes_back_to_the_quota(small_quota):
    c, jobs = small_quota
    upload = sum(len(data) for _, (_, data) in example_files())
    first = c.post("/v1/jobs", files=example_files())
    assert first.status_code == 202, first.text
    # Its outputs take the key to the quota: nothing more fits, not even a prompt.
    _succeed(jobs, first.json()["id"], output_bytes=upload // 2 + 1)
    assert_error(c.post("/v1/jobs/text", json={"prompt": "a bedroom with a bed"}), 413, "quota_exceeded")
    assert c.delete(f"/v1/jobs/{first.json()['id']}").status_code == 204
    assert c.post("/v1/jobs", files=example_files()).status_code == 202


def test_the_stored_bytes_follow_every_change_of_a_jobs_files(private):
    settings, client = private
    jobs = JobStore(client)

    def new(owner: str, sizes: list[int]) -> str:
        inputs = [InputFile(slot="masks", stored_as=f"m{i}.png", size=n) for i, n in enumerate(sizes)]
        return jobs.create(jobs.new(kind="panorama", queue="cpu", owner=owner, inputs=inputs)).id

    def held(owner: str) -> int:
        counted = int(client.get(stored_key(owner)) or 0)
        assert jobs.reconcile_stored(owner) == counted  # the records agree with the counter
        return counted

    a, b = new("k1", [100, 20]), new("k1", [5])
    new("k2", [7])
    assert (held("k1"), held("k2")) == (125, 7)
    _succeed(jobs, a, output_bytes=1000)
    assert held("k1") == 1125
    jobs.transition(b, "canceled", finished_at=now_iso())  # its files are deleted: it holds none
    assert held("k1") == 1120
    assert jobs.delete(jobs.get(b)) and held("k1") == 1120
    assert jobs.delete(jobs.get(a)) and held("k1") == 0
    assert held("k2") == 7
    with pytest.raises(ValueError, match="transition"):  # a change the counter would miss
        jobs.update(a, outputs=[])


def test_the_sweeper_corrects_a_stored_bytes_counter(private):
    settings, client = private
    jobs = JobStore(client)
    jobs.create(
        jobs.new(kind="panorama", queue="cpu", owner="k1", inputs=[InputFile(slot="panorama", stored_as="p", size=300)])
    )
    client.set(stored_key("k1"), 5)  # drifted (changed behind the store's back)
    client.set(stored_key("gone"), 40)  # a key whose jobs are all gone
    Sweeper(settings, make_celery(settings)).sweep()
    assert int(client.get(stored_key("k1"))) == 300
    assert int(client.get(stored_key("gone"))) == 0
    # Records from before the counter existed: the first quota check sums them.
    client.delete(stored_key("k1"))
    assert jobs.admit("k1", "j_next", cap=0, quota=350, incoming=100) == (QUOTA, 300)
    assert int(client.get(stored_key("k1"))) == 300
    assert jobs.admit("k1", "j_next", cap=0, quota=400, incoming=100) == (ADMITTED, 0)


def test_a_submission_answers_the_job_as_get_does(small_quota):
    """The 202 body is dumped by the route itself: byte for byte what FastAPI's response
    model gives GET for the same (still queued) job, with the same headers."""
    c, _ = small_quota
    headers = {"Idempotency-Key": secrets.token_hex(8)}
    for r in (
        c.post("/v1/jobs/text", json={"prompt": "a bedroom with a bed"}, headers=headers),
        c.post("/v1/jobs", files=example_files()),
    ):
        assert r.status_code == 202, r.text
        got = c.get(r.headers["location"])
        assert r.content == got.content
        assert r.headers["content-type"] == got.headers["content-type"] == "application/json"
    again = c.post("/v1/jobs/text", json={"prompt": "a bedroom with a bed"}, headers=headers)
    assert again.status_code == 202 and again.headers["idempotent-replayed"] == "true"
    assert again.json()["id"] == c.get(again.headers["location"]).json()["id"]
