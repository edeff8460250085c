"""A second, deployment-shaped service for the hardening tests, laid out like the
docker compose file: its own Redis, an S3 store (moto's server mode on 127.0.0.1),
`pano3d serve --api-only` with API keys and small limits, and Celery worker processes
that the tests start and kill themselves."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import redis

from service.jobs import HEARTBEAT_PREFIX
from service.settings import MIB, Settings
from worker.processes import spawn, stop, worker_command
from worker.redis_server import free_port

#: Key names of the deployment; each test uses its own, so rate limits and active-job
#: caps of one never reach another.
KEY_NAMES = ("alice", "bob", "corpus", "rate", "cap", "cancel", "kill", "s3")
BUCKET = "pano3d-test"
#: Limits of the deployment, small so the tests can reach them cheaply.
LIMITS = {
    "max_body_bytes": 2 * MIB,
    "max_image_pixels": 1024 * 512,
    "max_zip_bytes": 4 * MIB,
    "max_zip_files": 50,
    "rate_limit": 50.0,
    "rate_burst": 60,
    "max_active_jobs": 2,
    "lease_ttl": 3.0,
}
CORS_ORIGIN = "https://app.example"


def wait_for(check, timeout: float, what: str, interval: float = 0.1):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = check()
        if value:
            return value
        time.sleep(interval)
    raise TimeoutError(f"{what} did not happen within {timeout} s")


class MotoServer:
    """`python -m moto.server` on 127.0.0.1 and a free port (moto's own default is 0.0.0.0)."""

    def __init__(self, log: Path):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self._log = open(log, "wb")
        self.proc = spawn(
            [sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(self.port)],
            stdout=self._log,
            stderr=subprocess.STDOUT,
        )

    def wait(self) -> None:
        def up() -> bool:
            try:
                return httpx.get(self.url + "/moto-api/", timeout=2).status_code == 200
            except httpx.TransportError:
                return False

        wait_for(up, 60, "the moto server starting")

    def stop(self) -> None:
        stop(self.proc, [(signal.SIGTERM, 10.0)])
        self._log.close()


@dataclass
class WorkerPool:
    """Celery worker processes of the deployment (each in its own process group, so a
    test can SIGKILL a worker with its pool child, like a crashed container)."""

    env: dict[str, str]
    logs: Path
    redis: redis.Redis
    procs: list[subprocess.Popen] = field(default_factory=list)

    def start(self) -> subprocess.Popen:
        name = f"test{len(self.procs)}"
        log = open(self.logs / f"{name}.log", "wb")
        proc = spawn(
            worker_command(1, f"{name}@%h"),
            env=self.env,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        log.close()
        self.procs.append(proc)
        wait_for(lambda: any(self.redis.scan_iter(match=f"{HEARTBEAT_PREFIX}{name}@*")), 120, f"worker {name} ready")
        return proc

    def kill(self, proc: subprocess.Popen) -> None:
        os.killpg(proc.pid, signal.SIGKILL)  # the worker and its pool child: its own process group
        proc.wait()

    def stop_all(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                stop(proc, [(signal.SIGTERM, 15.0)])


@dataclass
class Deployment:
    base: str
    settings: Settings
    keys: dict[str, str]  # name -> key
    key_ids: dict[str, str]  # name -> key id (the jobs' owner)
    keys_file: Path
    workers: WorkerPool
    redis: redis.Redis

    def client(self, name: str | None, **kwargs) -> httpx.Client:
        """An HTTP client of the deployment, with key `name` (None: no key)."""
        headers = {"Authorization": f"Bearer {self.keys[name]}"} if name else {}
        return httpx.Client(base_url=self.base, headers=headers, timeout=httpx.Timeout(30.0, read=60.0), **kwargs)

    def storage(self):
        from service.storage.s3 import S3Storage

        return S3Storage.from_settings(self.settings)
