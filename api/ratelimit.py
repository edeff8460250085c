"""Per-key request rate limit: GCRA (a token bucket kept as one timestamp) in Redis.

`pano3d:rate:<owner>` holds the key's theoretical arrival time (TAT). A request is
allowed when it would not move the TAT more than `burst` intervals past now; the
script answers how long to wait otherwise, which becomes `Retry-After`. One Lua call
per request, shared by every API process; the clock is the API process's (they are
expected to be NTP-synced; a skew of milliseconds only shifts the bucket slightly).
"""

from __future__ import annotations

import math
import time

import redis.asyncio as aioredis

from api.errors import ApiError
from service.jobs import PREFIX

_GCRA = """
local now = tonumber(ARGV[1])
local interval = tonumber(ARGV[2])
local burst = tonumber(ARGV[3])
local tat = tonumber(redis.call('GET', KEYS[1]) or now)
if tat < now then tat = now end
local allow_at = tat + interval - burst * interval
if now < allow_at then return tostring(allow_at - now) end
redis.call('SET', KEYS[1], tostring(tat + interval), 'PX', math.ceil((tat + interval - now) * 1000) + 1)
return '0'
"""


class RateLimiter:
    def __init__(self, client: aioredis.Redis, rate: float, burst: int):
        self.rate = rate
        self.burst = burst
        self._script = client.register_script(_GCRA) if rate > 0 else None

    async def check(self, owner: str) -> None:
        """Count one request of `owner`; 429 with Retry-After when it is over the limit."""
        if self._script is None:
            return
        wait = float(
            await self._script(
                keys=[f"{PREFIX}rate:{owner}"], args=[repr(time.time()), repr(1.0 / self.rate), self.burst]
            )
        )
        if wait > 0:
            seconds = max(1, math.ceil(wait))
            raise ApiError(
                429,
                "rate_limited",
                f"too many requests with this API key: at most {self.rate:g} per "
                f"second (bursts of {self.burst}); retry in {seconds} s",
                {"Retry-After": str(seconds)},
            )
