"""The API process's connections, created once at startup and shared by all requests."""

from __future__ import annotations

from dataclasses import dataclass

import redis
import redis.asyncio as aioredis
from celery import Celery
from fastapi import Request

from worker.events import AsyncEventReader
from worker.jobs import JobStore
from worker.queue import make_celery
from worker.settings import Settings
from worker.storage import Storage, make_storage


@dataclass
class Services:
    settings: Settings
    redis: redis.Redis            # sync client: handlers that run in the thread pool
    aredis: aioredis.Redis        # async client: the event stream
    jobs: JobStore
    events: AsyncEventReader
    storage: Storage
    celery: Celery

    @classmethod
    def create(cls, settings: Settings) -> "Services":
        client = redis.Redis.from_url(settings.redis_url, health_check_interval=30)
        aclient = aioredis.Redis.from_url(settings.redis_url, health_check_interval=30)
        return cls(settings, client, aclient, JobStore(client, settings.event_stream_maxlen, settings.event_retention),
                   AsyncEventReader(aclient), make_storage(settings), make_celery(settings))

    async def close(self) -> None:
        await self.aredis.aclose()
        self.redis.close()


def services(request: Request) -> Services:
    """FastAPI dependency: the app's Services."""
    return request.app.state.services
