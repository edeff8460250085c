"""What a worker process needs to run jobs: settings, Redis, the job store, storage.

One context per process, built lazily after the fork (a Redis connection must not be
shared between a parent and its forked children).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import redis

from service.jobs import JobStore
from service.settings import Settings
from service.storage import Storage, make_storage


@dataclass(frozen=True)
class WorkerContext:
    settings: Settings
    redis: redis.Redis
    jobs: JobStore
    storage: Storage

    @classmethod
    def create(cls, settings: Settings) -> WorkerContext:
        client = redis.Redis.from_url(settings.redis_url, health_check_interval=30)
        jobs = JobStore(client, settings.event_stream_maxlen, settings.event_retention)
        return cls(settings, client, jobs, make_storage(settings))


_context: WorkerContext | None = None
_context_pid: int | None = None


def context() -> WorkerContext:
    """This process's context (from the PANO3D_* environment)."""
    global _context, _context_pid
    if _context is None or _context_pid != os.getpid():
        _context, _context_pid = WorkerContext.create(Settings.from_env()), os.getpid()
    return _context
