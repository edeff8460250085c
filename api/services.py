"""The API process's connections, created once at startup and shared by all requests."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import redis
import redis.asyncio as aioredis
from celery import Celery
from fastapi import Request

from api.keys import KeyRing
from api.ratelimit import RateLimiter
from worker.events import AsyncEventReader
from worker.jobs import JobStore
from worker.queue import make_celery
from worker.settings import Settings
from worker.storage import Storage, StorageError, make_storage

log = logging.getLogger("pano3d.api")


@dataclass
class Services:
    settings: Settings
    redis: redis.Redis            # sync client: handlers that run in the thread pool
    aredis: aioredis.Redis        # async client: the event stream, the rate limit
    jobs: JobStore
    events: AsyncEventReader
    storage: Storage
    celery: Celery
    keys: KeyRing
    limiter: RateLimiter

    @classmethod
    def create(cls, settings: Settings) -> "Services":
        client = redis.Redis.from_url(settings.redis_url, health_check_interval=30)
        # XREAD BLOCK waits up to the SSE keep-alive interval; redis-py's default 5 s
        # socket timeout would cut every longer wait off as an error.
        aclient = aioredis.Redis.from_url(settings.redis_url, health_check_interval=30,
                                          socket_timeout=settings.sse_keepalive + 10)
        storage = make_storage(settings)
        try:
            storage.check()  # creates the S3 bucket when configured to
        except StorageError as exc:  # /readyz reports it until the storage is back
            log.warning("storage is not ready: %s", exc)
        return cls(settings, client, aclient, JobStore(client, settings.event_stream_maxlen, settings.event_retention),
                   AsyncEventReader(aclient), storage, make_celery(settings), KeyRing(settings.keys_file),
                   RateLimiter(aclient, settings.rate_limit, settings.rate_burst))

    async def close(self) -> None:
        await self.aredis.aclose()
        self.redis.close()


def services(request: Request) -> Services:
    """FastAPI dependency: the app's Services."""
    return request.app.state.services
