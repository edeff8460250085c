"""Reading a job's event stream (Redis Stream `pano3d:job:<id>:events`).

Each entry has `type` (status, progress, done) and `data` (JSON). The SSE endpoint
sends the entry id as the SSE `id`, so a client's `Last-Event-ID` is exactly the
position to continue reading from: no event is lost or repeated on reconnect.
Writing happens in `service.jobs.JobStore` (in the same transaction as status changes).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass

import redis.asyncio as aioredis

from service.jobs import events_key, record_key, text

_STREAM_ID = re.compile(r"^\d{1,20}-\d{1,20}$")
#: Read position before the first entry.
START = "0-0"


def is_stream_id(text: str) -> bool:
    return bool(_STREAM_ID.match(text))


@dataclass(frozen=True)
class StreamEvent:
    id: str
    type: str
    data: str  # JSON text, passed through to SSE clients unchanged


class AsyncEventReader:
    def __init__(self, client: aioredis.Redis):
        self.r = client

    async def read(self, job_id: str, after: str, block_ms: int | None = None, count: int = 100) -> list[StreamEvent]:
        """Entries after `after`; with block_ms, wait up to that long for the first one."""
        # [(stream key, [(entry id, {field: value})])]: redis-py types the reply of RESP2 and
        # RESP3 at once; this client speaks RESP2.
        reply: list[tuple[bytes, list[tuple[bytes, dict[bytes, bytes]]]]] = await self.r.xread(  # type: ignore[assignment]
            {events_key(job_id): after}, count=count, block=block_ms
        )
        return [
            StreamEvent(text(eid), text(f[b"type"]), text(f[b"data"])) for _, entries in reply for eid, f in entries
        ]

    async def stream_exists(self, job_id: str) -> bool:
        return bool(await self.r.exists(events_key(job_id)))

    async def status(self, job_id: str) -> str | None:
        """The job's current status (None: no record)."""
        status: str | None = json.loads(await self.r.hget(record_key(job_id), "status") or "null")
        return status
