"""A full disk: a `pano3d serve` whose data folder (stored files, work areas, and its
Redis's append-only file) is a 50 MB tmpfs. Uploads and text jobs below the free-space
reserve are refused with 507 before anything is stored; a job that cannot write fails
with `insufficient_storage`; a Redis that cannot save makes /readyz not ready; a job
accepted without a queue message is sent again by the sweeper and finishes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import redis
from deployment import wait_for
from service_helpers import FAST, REPO, assert_error, example_files, wait_job, wait_ready

from service.jobs import JobStore
from service.schemas import InputFile, TextRequestInfo
from service.settings import Settings
from service.storage import LocalStorage, free_bytes, job_key
from worker.context import WorkerContext
from worker.processes import spawn, stop
from worker.redis_server import EmbeddedRedis, free_port
from worker.runjob import execute

MIB = 1 << 20
RESERVE = 8 * MIB
PROMPT = "a bedroom with a double bed"


@pytest.fixture(scope="module")
def small_disk(tmp_path_factory) -> Iterator[Path]:
    """A 50 MB tmpfs (mounting needs root, which CI has)."""
    where = tmp_path_factory.mktemp("small-disk")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=50m", "tmpfs", str(where)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a 50 MB tmpfs here ({done.stderr.decode().strip()}); these tests need root")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)


class Filler:
    """A file that takes the disk's free space down to a given amount."""

    def __init__(self, folder: Path):
        self.path = folder / "filler"

    def leave(self, free: int) -> None:
        self.clear()
        with open(self.path, "wb") as f:
            try:
                os.posix_fallocate(f.fileno(), 0, max(0, free_bytes(self.path.parent) - free))
            except OSError:  # asked for the last bytes: the disk is full, as wanted
                pass

    def clear(self) -> None:
        self.path.unlink(missing_ok=True)


@pytest.fixture(scope="module")
def disk_service(small_disk, tmp_path_factory):
    """(base URL, settings, Redis client, filler) of a service living on the small disk."""
    logs = tmp_path_factory.mktemp("disk-logs")
    server = EmbeddedRedis(small_disk / "redis", persistent=True)  # its AOF is on the small disk too
    url = server.start()
    settings = Settings(
        redis_url=url, data_dir=small_disk / "data", disk_reserve_bytes=RESERVE, lease_ttl=2.0, heartbeat_interval=1.0
    )
    port = free_port()
    log = open(logs / "serve.log", "wb")
    proc = spawn(
        [
            sys.executable,
            "-m",
            "pipeline.cli",
            "serve",
            "--port",
            str(port),
            "--data-dir",
            str(settings.data_dir),
            "--redis-url",
            url,
            "--log-level",
            "warning",
        ],
        env={**os.environ, **settings.to_env()},
        cwd=REPO,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    base = f"http://127.0.0.1:{port}"
    client = redis.Redis.from_url(url)
    filler = Filler(small_disk)
    try:
        wait_ready(base, proc)
        yield base, settings, client, filler
    finally:
        filler.clear()
        stop(proc, [(signal.SIGTERM, 30.0)])
        client.close()
        server.stop()
        log.close()


@pytest.fixture
def http(disk_service) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=disk_service[0], timeout=httpx.Timeout(30.0, read=120.0)) as c:
        yield c


def test_below_the_reserve_uploads_and_text_jobs_are_507_and_nothing_is_kept(disk_service, http):
    _, settings, client, filler = disk_service
    jobs_before = client.zcard("pano3d:jobs")
    filler.leave(RESERVE - MIB)
    try:
        r = http.post("/v1/jobs", files=example_files(), data={"options": '{"crops": {"size": 128}}'})
        assert_error(r, 507, "insufficient_storage", "PANO3D_DISK_RESERVE_BYTES")
        assert_error(http.post("/v1/jobs/text", json={"prompt": PROMPT, "size": 128}), 507, "insufficient_storage")
        ready = http.get("/readyz")
        assert ready.status_code == 503 and "below the reserve" in ready.json()["checks"]["disk"]
        assert client.zcard("pano3d:jobs") == jobs_before  # no record, so no job waits for a message
        assert not (settings.storage_dir / "jobs").exists() or not any((settings.storage_dir / "jobs").iterdir())
    finally:
        filler.clear()
    r = http.post("/v1/jobs/text", json={"prompt": PROMPT, "size": 128, "options": FAST})
    assert r.status_code == 202, r.text
    assert wait_job(http, r.json()["id"])["status"] == "succeeded"
    assert http.get("/readyz").status_code == 200
    # The worker removes the work area just after the job's last event; the next test counts on its space.
    wait_for(lambda: not any(settings.work_dir.iterdir()), 30, "the finished job's work area to go")


def test_a_job_that_cannot_write_fails_with_insufficient_storage(disk_service):
    _, settings, client, filler = disk_service
    ctx = WorkerContext(settings, client, JobStore(client), LocalStorage(settings.storage_dir))
    (pano,) = [data for slot, (_, data) in example_files(masks=False) if slot == "panorama"]
    job = ctx.jobs.new(
        kind="panorama",
        queue="cpu",
        owner="disk-test",
        options=FAST,
        inputs=[InputFile(slot="panorama", filename="pano.png", stored_as="panorama.png", size=len(pano))],
    )
    ctx.storage.put(job_key(job.id, "inputs", "panorama.png"), pano)
    filler.leave(RESERVE // 2)
    try:
        # No message is sent, and this runs it at once (the sweeper would send one only after lease_ttl).
        ctx.jobs.create(job)
        status = execute(job.id, ctx)
        assert status == "failed", (status, ctx.jobs.get(job.id))
    finally:
        filler.clear()
    error = ctx.jobs.get(job.id).error
    assert error.code == "insufficient_storage" and error.retryable is False, error
    assert "PANO3D_DISK_RESERVE_BYTES" in error.message and str(settings.data_dir) not in error.message


def test_a_queued_job_without_a_queue_message_is_sent_again(disk_service, http):
    # As if the API had died between the record and the message (or Redis lost the message).
    _, _, client, _ = disk_service
    jobs = JobStore(client)
    job = jobs.new(
        kind="text", queue="cpu", owner="anonymous", options=FAST, text=TextRequestInfo(prompt=PROMPT, seed=0, size=128)
    )
    jobs.create(job)
    final = wait_job(http, job.id)
    assert final["status"] == "succeeded", final["error"]


def test_a_redis_that_cannot_save_is_not_ready(disk_service, http):
    _, _, client, filler = disk_service
    filler.leave(0)
    try:

        def save_failed() -> bool:
            try:  # each write goes to the append-only file, on the full disk
                client.set("pano3d:test:fill", "x" * 65536)
            except redis.ResponseError:
                pass  # MISCONF: it refuses writes once a save failed
            return client.info("persistence")["aof_last_write_status"] != "ok"

        wait_for(save_failed, 20, "an AOF write error")
        ready = http.get("/readyz")
        assert ready.status_code == 503, ready.text
        assert "cannot save its data" in ready.json()["checks"]["redis"]
    finally:
        filler.clear()
    wait_for(lambda: http.get("/readyz").status_code == 200, 30, "readiness after the disk was freed")
