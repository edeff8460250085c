"""Fixtures of the service tests: real parts, shared by the whole session.

One embedded Redis (a private redis-server on a free port, never the system one), one
`pano3d serve --redis-url` process (uvicorn + a real Celery worker process) on a free
port, and an httpx client talking real HTTP to it. The hardening tests add a second,
deployment-shaped service (tests/service/deployment.py): API keys, small limits, S3
storage on a moto server, and worker processes of its own.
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
from deployment import BUCKET, CORS_ORIGIN, KEY_NAMES, LIMITS, Deployment, MotoServer, WorkerPool
from service_helpers import REPO, wait_ready

from api.keys import hash_line, new_key
from service.jobs import JobStore
from service.settings import Settings
from worker.processes import spawn, stop
from worker.redis_server import EmbeddedRedis, free_port

# The suite runs as root in CI; every `pano3d serve` it starts inherits this.
os.environ.setdefault("PANO3D_ALLOW_ROOT", "1")
#: Seconds between SSE keep-alives in the test service (short, so tests can see them).
KEEPALIVE = 0.5


@pytest.fixture(scope="session")
def redis_url(tmp_path_factory) -> Iterator[str]:
    server = EmbeddedRedis(tmp_path_factory.mktemp("redis"), persistent=False)
    yield server.start()
    server.stop()


@pytest.fixture(scope="session")
def settings(redis_url, tmp_path_factory) -> Settings:
    return Settings(
        redis_url=redis_url, data_dir=tmp_path_factory.mktemp("data"), sse_keepalive=KEEPALIVE, heartbeat_interval=1.0
    )


@pytest.fixture(scope="session")
def server(settings, tmp_path_factory) -> Iterator[str]:
    """Base URL of a running `pano3d serve` using the session's Redis."""
    port = free_port()
    log = open(tmp_path_factory.mktemp("logs") / "serve.log", "wb")
    env = {**os.environ, **settings.to_env()}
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
            settings.redis_url,
            "--log-level",
            "warning",
        ],
        env=env,
        cwd=REPO,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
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


@pytest.fixture(scope="session")
def moto(tmp_path_factory) -> Iterator[str]:
    """Endpoint URL of an S3 server (moto) on 127.0.0.1."""
    server = MotoServer(tmp_path_factory.mktemp("logs") / "moto.log")
    try:
        server.wait()
        yield server.url
    finally:
        server.stop()


@pytest.fixture(scope="session")
def deployment(moto, tmp_path_factory) -> Iterator[Deployment]:
    """`pano3d serve --api-only` with keys, limits and S3 storage, its own Redis, one worker."""
    root = tmp_path_factory.mktemp("deployment")
    keys = {name: new_key() for name in KEY_NAMES}
    keys_file = root / "keys.txt"
    keys_file.write_text("# test keys\n" + "".join(hash_line(k, name) + "\n" for name, k in keys.items()))
    server = EmbeddedRedis(root / "redis", persistent=False)
    url = server.start()
    settings = Settings(
        redis_url=url,
        data_dir=root / "data",
        keys_file=keys_file,
        storage="s3",
        s3_bucket=BUCKET,
        s3_endpoint_url=moto,
        s3_public_endpoint_url=moto.replace("127.0.0.1", "localhost"),
        s3_create_bucket=True,
        cors_origins=[CORS_ORIGIN],
        sse_keepalive=KEEPALIVE,
        heartbeat_interval=1.0,
        **LIMITS,
    )
    credentials = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing"}
    env = {**os.environ, **settings.to_env(), **credentials}
    client = redis.Redis.from_url(url)
    workers = WorkerPool(env, root, client)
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
        env=env,
        cwd=REPO,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    base = f"http://127.0.0.1:{port}"
    try:
        with pytest.MonkeyPatch.context() as mp:  # for the tests' own S3 client
            for name, value in credentials.items():
                mp.setenv(name, value)
            workers.start()
            wait_ready(base, api)
            ids = {name: key.split("_")[1] for name, key in keys.items()}
            yield Deployment(base, settings, keys, ids, keys_file, workers, client)
    finally:
        stop(api, [(signal.SIGTERM, 30.0)])
        workers.stop_all()
        client.close()
        server.stop()
        log.close()
