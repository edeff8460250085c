"""The API process's connections, created once at startup and shared by all requests.

Two async Redis pools: one for requests (`aredis`: a request waits up to
`redis_pool_timeout` for a free connection, then fails as `busy`, not as Redis being
away), one for event streams (`stream_redis`), whose `XREAD BLOCK` holds a connection for
up to the keep-alive interval; `streams` admits at most as many streams as that pool has
connections (api.streams), so open streams never take a request's connection.
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass
from typing import Any

import anyio
import redis
import redis.asyncio as aioredis
from celery import Celery
from fastapi import Request
from redis.asyncio.connection import AbstractConnection

from api.keys import KeyRing
from api.ratelimit import RateLimiter
from api.streams import StreamGate
from service.jobs import JobStore
from service.settings import Settings
from service.storage import LocalStorage, Storage, StorageError, make_storage
from worker.events import AsyncEventReader
from worker.queue import make_celery

#: Upload submissions an API process runs side by side when its storage is S3.
REMOTE_SUBMISSIONS = 8

log = logging.getLogger("pano3d.api")


class PoolBusy(redis.exceptions.MaxConnectionsError):
    """Every connection of a pool stayed in use for the whole wait: Redis is up, the API is busy."""


class WaitingPool(aioredis.BlockingConnectionPool):
    """A bounded pool whose full state is told apart from an unreachable Redis."""

    async def get_connection(self, *args: Any, **kwargs: Any) -> AbstractConnection:
        try:
            # redis-py leaves BlockingConnectionPool.get_connection unannotated (through super(),
            # untyped_calls_exclude does not reach it)
            connection: AbstractConnection = await super().get_connection(*args, **kwargs)  # type: ignore[no-untyped-call]
            return connection
        except redis.ConnectionError as exc:
            if isinstance(exc.__cause__, asyncio.TimeoutError):  # no free connection in time
                raise PoolBusy(
                    f"all {self.max_connections} Redis connections stayed in use for {self.timeout:g} s"
                ) from exc
            raise

    @property
    def in_use(self) -> int:
        return len(self._in_use_connections)


@dataclass
class Services:
    settings: Settings
    redis: redis.Redis  # sync client: the submit paths (the text route calls it on the event loop)
    aredis: aioredis.Redis  # async client of requests: job reads, the rate limit
    requests_pool: WaitingPool  # aredis's connections
    stream_redis: aioredis.Redis  # async client of event streams only
    jobs: JobStore
    events: AsyncEventReader
    streams: StreamGate
    storage: Storage
    celery: Celery
    keys: KeyRing
    limiter: RateLimiter
    # Upload submissions (image checks, stored inputs, the job's record and task), in
    # arrival order and `submissions_at_once(storage)` at a time.
    submissions: anyio.CapacityLimiter

    @classmethod
    def create(cls, settings: Settings) -> Services:
        client = redis.Redis.from_url(settings.redis_url, health_check_interval=30)
        requests = WaitingPool.from_url(
            settings.redis_url,
            max_connections=settings.redis_max_connections,
            timeout=settings.redis_pool_timeout,
            health_check_interval=30,
        )
        aclient = aioredis.Redis.from_pool(requests)
        # XREAD BLOCK waits up to the SSE keep-alive interval; redis-py's default 5 s
        # socket timeout would cut every longer wait off as an error. The gate admits no
        # more streams than this pool has connections, each using one at a time.
        streams = aioredis.ConnectionPool.from_url(
            settings.redis_url,
            max_connections=settings.sse_max_streams,
            health_check_interval=30,
            socket_timeout=settings.sse_keepalive + 10,
        )
        sclient = aioredis.Redis.from_pool(streams)
        storage = make_storage(settings)
        try:
            storage.check()  # creates the S3 bucket when configured to
        except StorageError as exc:  # /readyz reports it until the storage is back
            log.warning("storage is not ready: %s", exc)
        gate = StreamGate(settings.sse_max_streams, settings.sse_max_streams_per_key, settings.sse_keepalive)
        return cls(
            settings,
            client,
            aclient,
            requests,
            sclient,
            JobStore(client, settings.event_stream_maxlen, settings.event_retention),
            AsyncEventReader(sclient),
            gate,
            storage,
            make_celery(settings, results=False),
            KeyRing(settings.keys_file),
            RateLimiter(aclient, settings.rate_limit, settings.rate_burst),
            anyio.CapacityLimiter(submissions_at_once(storage)),
        )

    def request_pool(self) -> str:
        """For /readyz: how full the requests' Redis pool is."""
        pool = self.requests_pool
        return f"{pool.in_use} of {pool.max_connections} connections in use"

    async def close(self) -> None:
        await self.aredis.aclose()
        await self.stream_redis.aclose()
        self.redis.close()


def submissions_at_once(storage: Storage) -> int:
    """How many upload submissions an API process runs side by side. With local storage,
    one: every step holds the GIL (checking images, writing to the page cache, packing
    Redis commands), so forty in the thread pool at once only traded it back and forth
    (an upload cost the API 17 ms of CPU instead of 11) and served whichever thread won it,
    not the oldest request; one at a time also left out the thread hop between checking
    and submitting (docs/benchmarks.md). With S3 the inputs' uploads wait on the network,
    the GIL released, so several overlap."""
    return 1 if isinstance(storage, LocalStorage) else REMOTE_SUBMISSIONS


def app_services(request: Request) -> Services:
    """The app's Services, for code that has the request."""
    svc: Services = request.app.state.services
    return svc


async def services(request: Request) -> Services:
    """FastAPI dependency: the app's Services. Async because FastAPI runs a plain `def`
    dependency in the thread pool: a hop there and back for every request (0.3 - 0.4 ms
    of API CPU an upload, more than the lookup itself)."""
    return app_services(request)
