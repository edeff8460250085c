"""Admission of `/events` streams, so that streams cannot starve the rest of the API.

A stream waits in `XREAD BLOCK` for up to the keep-alive interval, holding one Redis
connection all that time. Streams therefore read through a pool of their own
(`Services.stream_redis`, `sse_max_streams` connections), and each API process admits
at most `sse_max_streams` open streams (more: 503 `busy`) and at most
`sse_max_streams_per_key` of one key (more: 429 `too_many_streams`). Requests keep
their own pool, which streams never touch. The counts are per API process: the event
loop is its only user, so they need no lock.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from api.errors import ApiError


class StreamGate:
    def __init__(self, total: int, per_key: int, retry_after: float):
        self.total = total
        self.per_key = per_key
        self.retry_after = str(max(1, math.ceil(retry_after)))
        self.open = 0
        self._by_owner: Counter[str] = Counter()

    def enter(self, owner: str) -> None:
        """Count one more open stream of `owner`; 429 or 503 (with Retry-After) when over a limit."""
        if self.per_key and self._by_owner[owner] >= self.per_key:
            raise ApiError(
                429,
                "too_many_streams",
                f"this API key has {self._by_owner[owner]} event streams open, "
                f"the most it may (PANO3D_SSE_MAX_STREAMS_PER_KEY = {self.per_key}); close one, or "
                "poll GET /v1/jobs/{id} instead",
                {"Retry-After": self.retry_after},
            )
        if self.open >= self.total:
            raise ApiError(
                503,
                "busy",
                f"the server has {self.open} event streams open, the most it serves at once "
                f"(PANO3D_SSE_MAX_STREAMS); retry in {self.retry_after} s",
                {"Retry-After": self.retry_after},
            )
        self.open += 1
        self._by_owner[owner] += 1

    def leave(self, owner: str) -> None:
        self.open -= 1
        self._by_owner[owner] -= 1
        if not self._by_owner[owner]:
            del self._by_owner[owner]

    @asynccontextmanager
    async def admitted(self, owner: str) -> AsyncIterator[None]:
        self.enter(owner)
        try:
            yield
        finally:
            self.leave(owner)

    def describe(self) -> str:
        """For /readyz: how full the stream pool is."""
        text = f"{self.open} of {self.total} open"
        return text + " (full: new streams get 503 busy)" if self.open >= self.total else text
