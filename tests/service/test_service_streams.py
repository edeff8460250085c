"""Event streams cannot starve the API: many open `/events` streams of one key leave
every other request working (streams read Redis through a pool of their own, capped
per key and per process), and a bad resume position is a 422 before any stream starts.

A service of its own (`pano3d serve --api-only`, keys, no rate limit so that only the
stream limits are at work, small stream limits) and jobs written straight into its
Redis: a queued job's stream stays open with keep-alives, which is what is needed.
"""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass

import httpx
import pytest
import redis
from deployment import wait_for
from service_helpers import REPO, assert_error

from api.keys import hash_line, new_key
from service.jobs import JobStore
from service.schemas import Job
from service.settings import Settings
from worker.processes import spawn, stop
from worker.redis_server import EmbeddedRedis, free_port

#: Streams one process keeps open; of one key. Small, so that a test reaches them cheaply.
MAX_STREAMS, PER_KEY = 60, 50


@dataclass
class StreamService:
    base: str
    keys: dict[str, str]
    jobs: JobStore
    owners: dict[str, str]

    def headers(self, name: str) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.keys[name]}"}

    def job(self, name: str) -> Job:
        """A queued job of key `name` (no worker runs here: it stays queued)."""
        return self.jobs.create(self.jobs.new(kind="panorama", queue="cpu", owner=self.owners[name]))


@pytest.fixture(scope="module")
def service(tmp_path_factory) -> Iterator[StreamService]:
    root = tmp_path_factory.mktemp("streams")
    keys = {name: new_key() for name in ("flood", "other", "third")}
    keys_file = root / "keys.txt"
    keys_file.write_text("".join(hash_line(k, name) + "\n" for name, k in keys.items()))
    server = EmbeddedRedis(root / "redis", persistent=False)
    url = server.start()
    settings = Settings(
        redis_url=url,
        data_dir=root / "data",
        keys_file=keys_file,
        rate_limit=0,
        sse_keepalive=1.0,
        sse_max_streams=MAX_STREAMS,
        sse_max_streams_per_key=PER_KEY,
    )
    port = free_port()
    log = open(root / "api.log", "wb")
    api = spawn(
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
        env={**os.environ, **settings.to_env()},
        cwd=REPO,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    base = f"http://127.0.0.1:{port}"
    client = redis.Redis.from_url(url)

    def up() -> bool:
        assert api.poll() is None, (root / "api.log").read_text()[-2000:]
        try:
            return httpx.get(base + "/healthz", timeout=2).status_code == 200
        except httpx.TransportError:
            return False

    try:
        wait_for(up, 60, "the API starting")
        yield StreamService(base, keys, JobStore(client), {n: k.split("_")[1] for n, k in keys.items()})
    finally:
        stop(api, [(signal.SIGTERM, 30.0)])
        client.close()
        server.stop()
        log.close()
    assert "Traceback" not in (root / "api.log").read_text(), (root / "api.log").read_text()[-3000:]


async def _open_streams(
    c: httpx.AsyncClient, svc: StreamService, name: str, n: int, opened: list, refused: list
) -> None:
    """Open n event streams of key `name`; open ones go to `opened` (left open), the
    others' (status, headers, body) to `refused`."""
    job = svc.job(name)

    async def one() -> None:
        request = c.build_request("GET", f"/v1/jobs/{job.id}/events", headers=svc.headers(name))
        r = await c.send(request, stream=True)
        if r.status_code == 200:
            opened.append(r)
        else:
            refused.append((r.status_code, r.headers, (await r.aread()).decode()))
            await r.aclose()

    await asyncio.gather(*(one() for _ in range(n)))


async def _flood(svc: StreamService) -> dict:
    limits = httpx.Limits(max_connections=None, max_keepalive_connections=None)
    async with httpx.AsyncClient(base_url=svc.base, limits=limits, timeout=httpx.Timeout(30.0)) as c:
        opened: list[httpx.Response] = []
        refused: list[tuple] = []
        await _open_streams(c, svc, "flood", 120, opened, refused)
        flood_open, flood_refused = len(opened), list(refused)
        # The flood holds its streams open (a keep-alive every second) while another key works.
        other = svc.job("other")
        answers = await asyncio.gather(
            *(c.get(url, headers=svc.headers("other")) for url in ["/v1/jobs", f"/v1/jobs/{other.id}"] * 10)
        )
        # A third key fills the process's remaining streams: the next one is 503 busy.
        refused.clear()
        await _open_streams(c, svc, "third", MAX_STREAMS - flood_open + 5, opened, refused)
        third_refused = list(refused)
        ready = await c.get("/readyz")
        for r in opened:
            await r.aclose()
        # Closed streams free their slots again (the server sees the disconnect at its next keep-alive).
        again = None
        for _ in range(40):
            again = await c.send(
                c.build_request("GET", f"/v1/jobs/{other.id}/events", headers=svc.headers("other")), stream=True
            )
            await again.aclose()
            if again.status_code == 200:
                break
            await asyncio.sleep(0.25)
    return {
        "flood_open": flood_open,
        "flood_refused": flood_refused,
        "answers": answers,
        "third_refused": third_refused,
        "ready": ready,
        "again": again,
    }


def test_many_streams_of_one_key_leave_other_keys_requests_working(service):
    got = asyncio.run(_flood(service))
    assert [r.status_code for r in got["answers"]] == [200] * 20, [r.text for r in got["answers"]][:3]
    assert got["flood_open"] == PER_KEY
    assert Counter(status for status, _, _ in got["flood_refused"]) == {429: 120 - PER_KEY}
    _, headers, body = got["flood_refused"][0]
    assert int(headers["retry-after"]) >= 1 and headers["content-type"] == "application/json"
    assert '"too_many_streams"' in body and str(PER_KEY) in body
    # The process's stream pool is full: busy, not "Redis not reachable".
    assert Counter(status for status, _, _ in got["third_refused"]) == {503: 5}
    _, headers, body = got["third_refused"][0]
    assert int(headers["retry-after"]) >= 1 and '"busy"' in body and "not reachable" not in body
    checks = got["ready"].json()["checks"]
    assert checks["streams"].startswith(f"{MAX_STREAMS} of {MAX_STREAMS} open"), checks
    assert got["again"].status_code == 200


@pytest.mark.parametrize("where", ["header", "query"])
@pytest.mark.parametrize("position", ["abc", "1-", "-1", "1700000000000-0x"])
def test_a_bad_resume_position_is_422_before_the_stream_starts(service, where, position):
    job = service.job("other")
    headers = service.headers("other") | ({"Last-Event-ID": position} if where == "header" else {})
    params = {"after": position} if where == "query" else {}
    r = httpx.get(f"{service.base}/v1/jobs/{job.id}/events", headers=headers, params=params, timeout=10)
    assert r.headers["content-type"] == "application/json"
    assert_error(r, 422, "invalid_request", "Last-Event-ID", "1700000000000-0")


@pytest.mark.filterwarnings("ignore:Using `httpx` with `starlette.testclient`")
def test_a_full_request_pool_is_503_busy_and_not_ready(tmp_path):
    """Every connection of the requests' pool held: a request waits, then gets 503 busy
    (not "Redis not reachable"), and /readyz says the pool is full. The app runs
    in-process here, so the test can hold the pool's connection in the app's own loop."""
    from fastapi.testclient import TestClient

    from api.app import create_app

    server = EmbeddedRedis(tmp_path / "redis", persistent=False)
    settings = Settings(
        redis_url=server.start(), data_dir=tmp_path / "data", redis_max_connections=1, redis_pool_timeout=0.2
    )
    try:
        with TestClient(create_app(settings)) as c:
            svc = c.app.state.services
            job = svc.jobs.create(svc.jobs.new(kind="panorama", queue="cpu"))
            assert c.get(f"/v1/jobs/{job.id}").status_code == 200
            pool = svc.aredis.connection_pool
            held = c.portal.call(pool.get_connection)
            try:
                r = c.get(f"/v1/jobs/{job.id}")
                assert_error(r, 503, "busy", "busy")
                assert r.headers["retry-after"] == "1" and "not reachable" not in r.text
                ready = c.get("/readyz")
                assert ready.status_code == 503 and ready.json()["checks"]["redis_pool"] == "1 of 1 connections in use"
            finally:
                c.portal.call(pool.release, held)
            assert c.get(f"/v1/jobs/{job.id}").status_code == 200
    finally:
        server.stop()


@pytest.mark.filterwarnings("ignore:Using `httpx` with `starlette.testclient`")
def test_a_redis_that_stops_answering_is_503_after_the_timeout(tmp_path):
    """A Redis that accepts connections and never answers (stalled, or a network path that
    drops packets): a text submission, whose Redis calls run on the event loop, is 503
    `unavailable` after redis-py's socket timeout (5 s), instead of holding the loop and
    every other request of the process for as long as Redis is silent."""
    import socket
    import threading

    from fastapi.testclient import TestClient

    from api.app import create_app

    silent = socket.create_server(("127.0.0.1", 0))
    held: list[socket.socket] = []
    threading.Thread(target=lambda: held.extend(iter(lambda: silent.accept()[0], None)), daemon=True).start()
    settings = Settings(redis_url=f"redis://127.0.0.1:{silent.getsockname()[1]}/0", data_dir=tmp_path / "data")
    answers: list = []
    try:
        with TestClient(create_app(settings)) as c:

            def submit() -> None:
                answers.append(c.post("/v1/jobs/text", json={"prompt": "a bedroom with a bed"}))

            worker = threading.Thread(target=submit, daemon=True)
            worker.start()
            worker.join(30)
            assert answers, "the submission was still waiting for Redis after 30 s"
            assert_error(answers[0], 503, "unavailable", "not reachable")
    finally:
        silent.close()
        for s in held:
            s.close()
