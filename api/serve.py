"""`pano3d serve`: the whole service on one machine, in one command.

Starts (in order) Redis - the configured one when reachable, else an embedded one in
the data directory - then a Celery worker process consuming both queues, then uvicorn
in this process. A worker or embedded Redis that dies is started again, with backoff
(worker.supervisor; `/readyz` shows it). Ctrl-C or SIGTERM stops them in reverse order: uvicorn finishes its
requests, the worker is asked for a warm shutdown (a running job's message goes back to
the queue when it has to be cut short; the job resumes from its checkpoints on the
next start), then Redis flushes its append-only file and exits.

`--api-workers N` above 1 runs N uvicorn processes on one listening socket (uvicorn's
own supervisor, which starts a dead one again): the API is stateless (jobs, rate limits,
idempotency and streams are in Redis), so they share the requests; their `/readyz`
reads the worker's and Redis's state from a file this process rewrites on every change.
They share new connections evenly too (api.accept).

`--api-only` runs uvicorn alone, against a Redis that must be reachable (a deployment
runs its workers and Redis separately, e.g. docker compose). Without API keys the
service only listens on a loopback address: anyone who can reach it could otherwise
read every job.
"""

from __future__ import annotations

import ipaddress
import json
import logging
import os
import signal
import subprocess
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING

import uvicorn
from uvicorn.supervisors import Multiprocess

from api.accept import BOARD_ENV, ConnectionBoard
from api.keys import KeyRing
from pipeline.errors import Pano3DError
from service.env import ENV_PREFIX
from service.settings import Settings
from worker.processes import spawn, stop, worker_command
from worker.redis_server import EmbeddedRedis, reachable
from worker.supervisor import Child, Supervisor, kill_group

if TYPE_CHECKING:
    from fastapi import FastAPI

log = logging.getLogger("pano3d.serve")
#: Seconds a running job gets to finish when the service stops, before it is requeued.
WORKER_GRACE = 10.0
#: The supervised children's state for the API processes of `--api-workers` above 1,
#: in the data directory.
STATUS_FILE = "serve-status.json"
#: The API processes' connection counts (api.accept), in the data directory.
BOARD_FILE = "api-connections.bin"
#: Most API processes (`--api-workers`).
MAX_API_WORKERS = 64


class StatusFile:
    """`Supervisor.status()` shared through a file: written (atomically, on change) by
    `pano3d serve`, read by each `/readyz` of its API processes."""

    def __init__(self, path: Path):
        self.path = path
        self._last: dict[str, tuple[bool, str]] | None = None

    def write(self, status: dict[str, tuple[bool, str]]) -> None:
        if status == self._last:
            return
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(status))
        os.replace(tmp, self.path)
        self._last = status

    def read(self) -> dict[str, tuple[bool, str]]:
        try:
            status = json.loads(self.path.read_text())
        except (OSError, ValueError):
            return {"serve": (False, f"no state of the supervised processes in {self.path.name}")}
        return {name: (bool(ok), str(text)) for name, (ok, text) in status.items()}


def supervised_app() -> FastAPI:
    """The app of one of several API processes (`--api-workers`): settings from the
    environment `pano3d serve` set, supervision from its status file."""
    from api.app import create_app

    settings = Settings.from_env()
    return create_app(settings, supervision=StatusFile(settings.data_dir / STATUS_FILE).read)


class _Stop(Exception):
    """A stop signal arrived outside uvicorn's own handling."""


def _raise_stop(signum: int, frame: FrameType | None) -> None:
    raise _Stop(signal.Signals(signum).name)


def is_loopback(host: str) -> bool:
    try:
        return host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:  # another host name: it may resolve to anything
        return False


def check_user(allow_root: bool, euid: int | None = None) -> None:
    """Pano3DError when running as root without `allow_root`: the API and the worker handle
    every client's files, so a flaw in either should not come with root's rights."""
    euid = os.geteuid() if euid is None else euid
    if euid == 0 and not allow_root:
        raise Pano3DError(
            "refusing to run the service as root: the worker writes every job's files, and a flaw "
            "should not come with root's rights. Run it as an ordinary user, or pass --allow-root "
            f"(`make run SERVE_ARGS=--allow-root`, or {ENV_PREFIX}ALLOW_ROOT=1) if this machine is "
            "yours alone"
        )


def check_bind(host: str, keys: KeyRing) -> None:
    """Pano3DError unless `host` is a loopback address or API keys are configured."""
    if is_loopback(host):
        return
    if not keys.enabled:
        raise Pano3DError(
            f"refusing to listen on {host} without API keys: anyone who can reach it could read and "
            "submit every job. Create a key with `pano3d keys create | tee /dev/stderr | tail -n 1 "
            ">> keys.txt` and pass --keys-file keys.txt (or PANO3D_KEYS_FILE), or listen on 127.0.0.1"
        )
    if not len(keys):
        raise Pano3DError(
            f"refusing to listen on {host}: the keys file {keys.path} holds no keys; add one with "
            f"`pano3d keys create | tee /dev/stderr | tail -n 1 >> {keys.path}`"
        )


def serve(
    host: str,
    port: int,
    data_dir: Path,
    redis_url: str | None,
    workers: int,
    log_level: str = "info",
    keys_file: Path | None = None,
    api_only: bool = False,
    api_workers: int = 1,
) -> int:
    logging.basicConfig(level=log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if not 1 <= api_workers <= MAX_API_WORKERS:
        raise Pano3DError(f"--api-workers must be 1 .. {MAX_API_WORKERS}, got {api_workers}")
    data_dir = data_dir.resolve()
    base = Settings.from_env(data_dir=data_dir, keys_file=keys_file)
    check_bind(host, KeyRing(base.keys_file))
    if api_only and not (redis_url and reachable(redis_url)):
        raise Pano3DError(
            f"--api-only needs a reachable Redis; {redis_url or 'no --redis-url'} is not "
            "(start Redis, or drop --api-only to run an embedded one)"
        )
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _raise_stop)
    embedded: EmbeddedRedis | None = None
    worker: Child | None = None
    supervisor: Supervisor | None = None
    try:
        if redis_url and reachable(redis_url):
            url = redis_url
        else:
            if redis_url:
                log.warning("Redis at %s is not reachable; starting an embedded one instead", redis_url)
            embedded = EmbeddedRedis(data_dir / "redis")
            url = embedded.start()
            log.info("embedded Redis at %s (data in %s)", url, embedded.folder)
        settings = base.model_copy(update={"redis_url": url})
        children = [Child("redis", embedded.restart, embedded.proc)] if embedded is not None else []
        if not api_only:
            command = worker_command(workers, f"pano3d-{os.getpid()}@%h", log_level)
            env = {**os.environ, **settings.to_env()}

            def start_worker() -> subprocess.Popen[bytes]:
                return spawn(command, env=env)

            worker = Child("worker", start_worker, start_worker(), cleanup=kill_group)
            children.append(worker)
        status = StatusFile(data_dir / STATUS_FILE) if api_workers > 1 and children else None
        supervisor = Supervisor(children, publish=status.write if status is not None else None)
        log.info("serving on http://%s:%d (API docs at /docs, data in %s)", host, port, data_dir)
        if api_workers == 1:
            from api.app import create_app

            app = create_app(settings, supervision=supervisor.status if children else None)
            server = uvicorn.Server(
                uvicorn.Config(app, host=host, port=port, log_level=log_level, timeout_graceful_shutdown=5)
            )
            supervisor.start()
            server.run()  # exits the process with 1 when it cannot bind (it logs why)
        else:
            if status is not None:
                status.write(supervisor.status())  # before the first API process can ask
            os.environ.update(settings.to_env())  # the API processes' settings (they are spawned)
            try:
                ConnectionBoard.create(data_dir / BOARD_FILE, api_workers)
                os.environ[BOARD_ENV] = str(data_dir / BOARD_FILE)
            except OSError as exc:
                log.warning(
                    "the API processes will not share connections evenly: %s is not writable (%s)", data_dir, exc
                )
            factory = "api.serve:supervised_app" if status is not None else "api.app:create_app"
            config = uvicorn.Config(
                factory,
                factory=True,
                host=host,
                port=port,
                log_level=log_level,
                timeout_graceful_shutdown=5,
                workers=api_workers,
                loop="api.accept:BalancedAcceptLoop",
            )
            supervisor.start()
            Multiprocess(config, sockets=[config.bind_socket()]).run()  # until SIGINT or SIGTERM
    except _Stop:
        pass
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):  # a second Ctrl-C must not abort the cleanup
            signal.signal(sig, signal.SIG_IGN)
        if supervisor is not None:
            supervisor.stop()
        if worker is not None and worker.proc is not None:
            stop(worker.proc, [(signal.SIGTERM, WORKER_GRACE), (signal.SIGQUIT, 5.0)])
        if embedded is not None:
            embedded.stop()
        if supervisor is not None:
            supervisor.close()
        if api_workers > 1:
            stop_resource_tracker()
        (data_dir / STATUS_FILE).unlink(missing_ok=True)
        (data_dir / BOARD_FILE).unlink(missing_ok=True)
    return 0


def stop_resource_tracker() -> None:
    """Stop multiprocessing's resource tracker and wait for it. Spawning the API processes
    (uvicorn's Multiprocess) starts it as a child of this process, and on its own it only
    exits after noticing that this one has: `pano3d serve` would return with a child still
    running, which a supervisor (systemd, docker) may count as a process left behind. The
    tracker has no public stop; its private `_stop` closes the pipe and reaps it, and is
    skipped where a Python lacks it."""
    from multiprocessing import resource_tracker

    tracker = getattr(resource_tracker, "_resource_tracker", None)
    stop_tracker = getattr(tracker, "_stop", None)
    if stop_tracker is not None:
        stop_tracker()
