"""Worker process hooks: load the heavy parts once per child process (after the fork:
the pipeline, its default backends and the models of `PANO3D_WARM_BACKENDS`), keep a
heartbeat key in Redis while the worker runs (`/readyz` looks for it), and run the
sweeper that requeues jobs whose worker vanished (worker.sweeper)."""

from __future__ import annotations

import json
import logging
import os
import threading
from typing import Any

import redis
from celery.signals import worker_process_init, worker_ready, worker_shutdown

from service.jobs import HEARTBEAT_PREFIX
from service.settings import Settings
from worker.sweeper import Sweeper

log = logging.getLogger("pano3d.worker")


@worker_process_init.connect  # type: ignore[untyped-decorator]  # celery ships no type information
def _preload(**_: object) -> None:
    """Set the child's compute threads, import the pipeline and its default backends in
    it and load the models of the warm backends, once, so the first job does not pay
    for them and nothing CUDA-related exists before the fork."""
    try:
        from pipeline.threads import set_threads

        settings = Settings.from_env()
        set_threads(settings.worker_threads)
        import pipeline.io  # noqa: F401  (load_inputs and its decoders)
        from pipeline import registry
        from pipeline.assets import AssetLibrary
        from pipeline.runner import Pipeline
        from worker.context import context

        pipe = Pipeline()
        for stage in registry.STAGES:
            backend = registry.get(stage, pipe.backend_name(stage))
            if backend.available().ok:
                backend.load()
        AssetLibrary.default()
        context()
    except Exception:  # a job will report the same problem with its own error
        log.exception("preloading the pipeline failed")
        return
    warm_models(settings.warm_backends)


def warm_models(names: list[str]) -> dict[str, list[str]]:
    """Load the published models of the backends or backend options `names` ("stage.name",
    "stage.key=value": `pipeline.registry.warm`) on device auto
    (`pipeline.device`: the GPU when there is one) into this process's model caches,
    where the jobs' own loads find them (same folder, class and device); returns the
    folders loaded per backend. A backend that cannot load is logged and skipped: its
    jobs report the same error themselves."""
    loaded: dict[str, list[str]] = {}
    if not names:
        return loaded
    from pipeline import registry
    from pipeline.device import resolve_device

    on = str(resolve_device("auto"))
    for item in names:
        try:
            loaded[item] = registry.warm(item, on)
        except Exception:  # logged with its cause; the worker still serves every other job
            log.exception("warming %s on %s failed", item, on)
            continue
        log.info("warmed %s on %s: %s", item, on, ", ".join(loaded[item]) or "no published model")
    return loaded


class Heartbeat:
    """`pano3d:worker:<node>` = JSON {node, pid, queues}, refreshed every interval and
    expiring after three missed beats."""

    def __init__(self, settings: Settings, node: str, queues: list[str]):
        self.client = redis.Redis.from_url(settings.redis_url)
        self.key = HEARTBEAT_PREFIX + node
        self.value = json.dumps({"node": node, "pid": os.getpid(), "queues": queues})
        self.interval = settings.heartbeat_interval
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, name="pano3d-heartbeat", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        try:
            self.client.delete(self.key)
        except redis.RedisError:
            pass  # Redis already gone: the key expires by itself

    def _beat(self) -> None:
        ttl = max(1, int(self.interval * 3))
        while not self._stop.is_set():
            try:
                self.client.set(self.key, self.value, ex=ttl)
            except redis.RedisError as exc:  # Redis away for a moment: the key expires, /readyz says so
                log.warning("heartbeat failed: %s", exc)
            self._stop.wait(self.interval)


_heartbeat: Heartbeat | None = None
_sweeper: Sweeper | None = None


@worker_ready.connect  # type: ignore[untyped-decorator]  # celery ships no type information
def _start_heartbeat(sender: Any, **_: object) -> None:  # sender: the celery WorkController
    global _heartbeat, _sweeper
    settings = Settings.from_env()
    queues = sorted(q.name for q in sender.app.amqp.queues.consume_from.values())
    _heartbeat = Heartbeat(settings, sender.hostname, queues)
    _heartbeat.start()
    _sweeper = Sweeper(settings, sender.app)
    _sweeper.start()


@worker_shutdown.connect  # type: ignore[untyped-decorator]  # celery ships no type information
def _stop_heartbeat(**_: object) -> None:
    if _sweeper is not None:
        _sweeper.stop()
    if _heartbeat is not None:
        _heartbeat.stop()
