"""Fixtures of the service tests: real parts, shared by the whole session.

One embedded Redis (a private redis-server on a free port, never the system one), one
`pano3d serve --redis-url` process (uvicorn + a real Celery worker process) on a free
port, and an httpx client talking real HTTP to it.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Iterator

import httpx
import pytest
import redis
from service_helpers import REPO, wait_ready

from worker.jobs import JobStore
from worker.processes import spawn, stop
from worker.redis_server import EmbeddedRedis, free_port
from worker.settings import Settings

#: Seconds between SSE keep-alives in the test service (short, so tests can see them).
KEEPALIVE = 0.5


@pytest.fixture(scope="session")
def redis_url(tmp_path_factory) -> Iterator[str]:
    server = EmbeddedRedis(tmp_path_factory.mktemp("redis"), persistent=False)
    yield server.start()
    server.stop()


@pytest.fixture(scope="session")
def settings(redis_url, tmp_path_factory) -> Settings:
    return Settings(redis_url=redis_url, data_dir=tmp_path_factory.mktemp("data"), sse_keepalive=KEEPALIVE,
                    heartbeat_interval=1.0)


@pytest.fixture(scope="session")
def server(settings, tmp_path_factory) -> Iterator[str]:
    """Base URL of a running `pano3d serve` using the session's Redis."""
    port = free_port()
    log = open(tmp_path_factory.mktemp("logs") / "serve.log", "wb")
    env = {**os.environ, **settings.to_env()}
    proc = spawn([sys.executable, "-m", "pipeline.cli", "serve", "--port", str(port), "--data-dir",
                  str(settings.data_dir), "--redis-url", settings.redis_url, "--log-level", "warning"],
                 env=env, cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    try:
        wait_ready(base, proc)
        yield base
    finally:
        stop(proc, [(signal.SIGTERM, 30.0)])
        log.close()


@pytest.fixture(scope="session")
def client(server) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server, timeout=httpx.Timeout(30.0, read=60.0)) as c:
        yield c


@pytest.fixture(scope="session")
def rclient(redis_url) -> Iterator[redis.Redis]:
    r = redis.Redis.from_url(redis_url)
    yield r
    r.close()


@pytest.fixture(scope="session")
def jobs(rclient) -> JobStore:
    return JobStore(rclient)
