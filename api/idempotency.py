"""`Idempotency-Key` (IETF draft-ietf-httpapi-idempotency-key-header).

- same key, same body: the job the first request created;
- same key, different body: 422;
- same key while the first request is still being handled: 409.

`pano3d:idem:<owner>:<sha256 of key>` holds {fingerprint, job_id} for the key's lifetime;
a `...:lock` key (SET NX with an expiry, so a crashed request cannot hold it forever)
marks a request in progress. `owner` scopes keys per client; it becomes the API key
with the hardening issue and is "anonymous" until then.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Iterator
from contextlib import contextmanager

import redis

from api.errors import ApiError
from service.jobs import PREFIX

#: Printable ASCII, as the header is a structured-field string; a UUID is typical.
KEY_PATTERN = r"^[\x21-\x7e]{1,255}$"
_KEY = re.compile(KEY_PATTERN)
#: The header as the OpenAPI document describes it (a key that does not match is 400).
KEY_SCHEMA = {"type": "string", "pattern": KEY_PATTERN, "minLength": 1, "maxLength": 255}
#: Seconds a request may hold the lock (creating a job takes well under a second).
LOCK_SECONDS = 60


class IdempotencyStore:
    def __init__(self, client: redis.Redis, ttl: int, owner: str = "anonymous"):
        self.r = client
        self.ttl = ttl
        self.owner = owner

    def _key(self, key: str) -> str:
        return f"{PREFIX}idem:{self.owner}:{hashlib.sha256(key.encode()).hexdigest()}"

    def lock_key(self, key: str) -> str:
        """The Redis key that marks a request with this Idempotency-Key in progress."""
        return self._key(key) + ":lock"

    def _existing(self, key: str, fingerprint: str) -> str | None:
        raw = self.r.get(self._key(key))
        if raw is None:
            return None
        record = json.loads(raw)
        if record["fingerprint"] != fingerprint:
            raise ApiError(
                422,
                "idempotency_key_reused",
                "this Idempotency-Key was used with a different request body; use a new key per request",
            )
        job_id: str = record["job_id"]
        return job_id

    @contextmanager
    def claim(self, key: str | None, fingerprint: str) -> Iterator[str | None]:
        """Yield the job id of an earlier identical request, or None while holding the
        key's lock; call `remember` inside the block after creating the job."""
        if key is None:
            yield None
            return
        if not _KEY.match(key):
            raise ApiError(
                400,
                "invalid_idempotency_key",
                "Idempotency-Key must be 1-255 printable ASCII characters (a UUID is a good choice)",
            )
        existing = self._existing(key, fingerprint)
        if existing is not None:
            yield existing
            return
        lock = self.lock_key(key)
        if not self.r.set(lock, "1", nx=True, ex=LOCK_SECONDS):
            raise ApiError(
                409,
                "idempotency_key_in_use",
                "a request with this Idempotency-Key is still being processed; retry in a moment",
                {"Retry-After": "1"},
            )
        try:
            # The first request may have finished between the lookup and the lock.
            yield self._existing(key, fingerprint)
        finally:
            self.r.delete(lock)

    def remember(self, key: str | None, fingerprint: str, job_id: str) -> None:
        if key is not None:
            self.r.set(self._key(key), json.dumps({"fingerprint": fingerprint, "job_id": job_id}), ex=self.ttl)
