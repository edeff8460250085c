"""Job records in Redis: one hash per job, a sorted set for listing, status counters.

Layout (all under the `pano3d:` prefix):
- `job:<id>`          hash; every field of `schemas.Job`, JSON-encoded
- `jobs`              sorted set of job ids, all with score 0: ids start with their
                      creation time in hex, so lexicographic order is time order and
                      `ZREVRANGEBYLEX` pages newest-first with the last id as cursor
- `job:<id>:events`   the job's event stream (worker.events)
- `job:<id>:cancel`   set when cancellation was asked for (checked between stages)
- `job:<id>:lease`    the worker running the job (worker.lease), expiring unless renewed
- `owner:<key id>:jobs`    sorted set like `jobs`, of one API key's jobs
- `owner:<key id>:active`  set of that key's queued and running jobs (the active-job cap)
- `owner:<key id>:stored`  bytes of inputs and outputs that key's jobs hold (the storage
                      quota): moved with every change of a job's files in the same
                      transaction, set again from the records by `reconcile_stored`
- `running`           set of running jobs (the sweeper looks for lapsed leases there)
- `stats:status`      hash status -> number of jobs in it (for /metrics)
- `stats:stage_seconds`, `stats:stage_count`   hashes stage -> sum / count
- `worker:<node>`     a live worker's heartbeat, expiring after three missed beats
- `rate:<key id>`     the key's rate-limit state (api.ratelimit)

Status changes go through `transition`, a WATCH/MULTI transaction that moves the
counters (the owner's stored bytes too: outputs arrive with `succeeded`, a `canceled`
job holds nothing), the sets and appends the event atomically with the new status, so a reader
never sees a terminal status without its terminal event. With `expect` it changes
the status only from the given ones: that is how the API's cancel of a queued job and
a worker's start of the same job can race safely (exactly one of them wins).
"""

from __future__ import annotations

import json
import logging
import re
import secrets
import time
from collections.abc import Collection, Mapping
from datetime import UTC, datetime
from typing import Any

import redis
import redis.asyncio as aioredis
from redis.typing import EncodableT, FieldT

from service.schemas import TERMINAL, Job, job_urls

log = logging.getLogger("pano3d.jobs")
PREFIX = "pano3d:"
JOBS_INDEX = PREFIX + "jobs"
RUNNING = PREFIX + "running"
STATUS_COUNTS = PREFIX + "stats:status"
STAGE_SECONDS = PREFIX + "stats:stage_seconds"
STAGE_COUNT = PREFIX + "stats:stage_count"
#: `<prefix><worker node>`: a live worker's heartbeat (worker.lifecycle), read by /readyz.
HEARTBEAT_PREFIX = PREFIX + "worker:"
#: A job id (the API's `cursor` parameter is one too).
JOB_ID_PATTERN = r"^j_[0-9a-f]{12}_[0-9a-f]{10}$"
_JOB_ID = re.compile(JOB_ID_PATTERN)


def record_key(job_id: str) -> str:
    return f"{PREFIX}job:{job_id}"


def events_key(job_id: str) -> str:
    return f"{PREFIX}job:{job_id}:events"


def cancel_key(job_id: str) -> str:
    return f"{PREFIX}job:{job_id}:cancel"


def lease_key(job_id: str) -> str:
    return f"{PREFIX}job:{job_id}:lease"


def owner_index(owner: str) -> str:
    return f"{PREFIX}owner:{owner}:jobs"


def active_key(owner: str) -> str:
    return f"{PREFIX}owner:{owner}:active"


def stored_key(owner: str) -> str:
    return f"{PREFIX}owner:{owner}:stored"


#: The record fields `held_bytes` reads.
HELD_FIELDS = ("status", "inputs", "outputs")


def held_bytes(status: str, inputs: list[Any], outputs: list[Any]) -> int:
    """Bytes of stored files a job with these fields holds: its inputs and outputs as
    listed (sizes are recorded when files are stored), none once canceled (a canceled
    job's files are deleted). `inputs`/`outputs`: the records' JSON dicts or the models."""
    if status == "canceled":
        return 0
    return sum(f["size"] if isinstance(f, dict) else f.size for files in (inputs, outputs) for f in files)


def _held_raw(row: list[bytes | str | None]) -> int:
    """`held_bytes` of a record's HMGET of HELD_FIELDS (all None: no record, nothing held)."""
    status, inputs, outputs = row
    if status is None:
        return 0
    return held_bytes(json.loads(status), json.loads(inputs or "[]"), json.loads(outputs or "[]"))


# A submission's admission, one round trip: {QUOTA, used} when `incoming` more bytes
# would take the owner past `quota` (0: none), {CAPPED, 0} when its active set holds
# `cap` others already (0: no limit), {UNCOUNTED, 0} when the quota needs a stored-bytes
# counter there is none of yet; else the job joins the active set: {ADMITTED, 0}. One
# script, so concurrent submissions cannot both pass the cap.
_ADMIT = """
local quota = tonumber(ARGV[3])
if quota > 0 then
  local used = redis.call('GET', KEYS[2])
  if not used then
    return {2, 0}
  end
  if tonumber(used) + tonumber(ARGV[4]) > quota then
    return {0, tonumber(used)}
  end
end
local cap = tonumber(ARGV[2])
if cap > 0 and redis.call('SISMEMBER', KEYS[1], ARGV[1]) == 0 and redis.call('SCARD', KEYS[1]) >= cap then
  return {-1, 0}
end
redis.call('SADD', KEYS[1], ARGV[1])
return {1, 0}
"""
#: `JobStore.admit`'s answers.
ADMITTED, QUOTA, CAPPED = 1, 0, -1
_UNCOUNTED = 2


def new_job_id() -> str:
    """`j_<ms since epoch, 12 hex>_<10 random hex>`: unique, URL-safe, sorts by creation."""
    return f"j_{int(time.time() * 1000):012x}_{secrets.token_hex(5)}"


def is_job_id(text: str) -> bool:
    return bool(_JOB_ID.match(text))


def text(reply: bytes | str) -> str:
    """A Redis reply as text. The service's clients leave replies undecoded (bytes);
    redis-py's types cannot tell such a client from a decoding one."""
    return reply.decode() if isinstance(reply, bytes) else reply


def now_iso() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _encode(fields: dict[str, Any]) -> dict[FieldT, EncodableT]:
    return {k: json.dumps(v, separators=(",", ":")) for k, v in fields.items()}


class JobStore:
    """Reads and writes job records. Thread-safe (redis-py pools connections)."""

    def __init__(self, client: redis.Redis, stream_maxlen: int = 10_000, event_retention: int = 7 * 24 * 3600):
        self.r = client
        self.stream_maxlen = stream_maxlen
        self.event_retention = event_retention
        self._admit = client.register_script(_ADMIT)

    def create(self, job: Job) -> Job:
        fields = _encode(job.model_dump(mode="json"))
        with self.r.pipeline(transaction=True) as p:
            p.hset(record_key(job.id), mapping=fields)
            p.zadd(JOBS_INDEX, {job.id: 0})
            p.zadd(owner_index(job.owner), {job.id: 0})
            if job.status not in TERMINAL:
                p.sadd(active_key(job.owner), job.id)
            held = held_bytes(job.status, job.inputs, job.outputs)
            if held:
                p.incrby(stored_key(job.owner), held)
            p.hincrby(STATUS_COUNTS, job.status, 1)
            self._append(p, job.id, "status", {"status": job.status, "attempt": job.attempts})
            p.execute()
        return job

    def new(self, **fields: Any) -> Job:
        """A queued job object (not stored yet) with a fresh id and timestamps."""
        job_id = new_job_id()
        stamp = now_iso()
        return Job(id=job_id, status="queued", created_at=stamp, updated_at=stamp, urls=job_urls(job_id), **fields)

    def get(self, job_id: str) -> Job | None:
        return _decode(self.r.hgetall(record_key(job_id)) if is_job_id(job_id) else {})

    def list(
        self, limit: int = 20, cursor: str | None = None, owner: str | None = None
    ) -> tuple[list[Job], str | None]:
        """Newest first (of one owner's jobs, or all); returns (jobs, cursor of the next page or None)."""
        high = f"({cursor}" if cursor else "+"
        index = JOBS_INDEX if owner is None else owner_index(owner)
        ids = [text(i) for i in self.r.zrevrangebylex(index, high, "-", start=0, num=limit + 1)]
        page, more = ids[:limit], len(ids) > limit
        jobs = [j for j in (self.get(i) for i in page) if j is not None]
        return jobs, (page[-1] if more and page else None)

    def update(self, job_id: str, **fields: Any) -> None:
        """Set fields that are not the status (progress, stages, objects, ...)."""
        if not fields.keys().isdisjoint(HELD_FIELDS):  # the stored-bytes counter moves with these
            raise ValueError(f"{', '.join(HELD_FIELDS)} change only through transition()")
        fields["updated_at"] = now_iso()
        self.r.hset(record_key(job_id), mapping=_encode(fields))

    def admit(self, owner: str, job_id: str, cap: int, quota: int = 0, incoming: int = 0) -> tuple[int, int]:
        """(ADMITTED, 0) after counting `job_id` among the owner's active jobs; (QUOTA, bytes
        the owner's jobs hold) when `incoming` more would pass `quota` (0: no quota);
        (CAPPED, 0) when `cap` jobs are active already (0: no cap). The quota is checked first."""
        keys = [active_key(owner), stored_key(owner)]
        while True:
            answer, used = self._admit(keys=keys, args=[job_id, cap, quota, incoming])
            if answer != _UNCOUNTED:
                return int(answer), int(used)
            self.reconcile_stored(owner)  # jobs from before the counter: sum them once

    def release_active(self, owner: str, job_id: str) -> None:
        """Undo an `admit` of a job that was never created."""
        self.r.srem(active_key(owner), job_id)

    def transition(
        self,
        job_id: str,
        status: str,
        event: dict[str, Any] | None = None,
        expect: Collection[str] | None = None,
        unless_canceled: bool = False,
        **fields: Any,
    ) -> Job | None:
        """Set the status (and other fields) and append a `status` event, atomically.

        A terminal status appends the terminal `done` event carrying the final job
        object instead, and starts the stream's retention clock. With `expect`, only a
        job whose status is one of those changes; with `unless_canceled`, only one whose
        cancel was not asked for; otherwise it returns None.
        """
        key = record_key(job_id)
        fields = {**fields, "status": status, "updated_at": now_iso()}
        with self.r.pipeline(transaction=True) as p:
            while True:
                try:
                    p.watch(key, *([cancel_key(job_id)] if unless_canceled else []))
                    raw = p.hgetall(key)
                    if not raw:
                        raise KeyError(f"job {job_id} does not exist")
                    if unless_canceled and p.exists(cancel_key(job_id)):
                        return None
                    current = {text(k): json.loads(v) for k, v in raw.items()}
                    if expect is not None and current["status"] not in expect:
                        return None  # leaving the block unwatches
                    job = Job.model_validate(current | json.loads(json.dumps(fields, default=_jsonable)))
                    moved = held_bytes(job.status, job.inputs, job.outputs) - held_bytes(
                        current["status"], current.get("inputs", []), current.get("outputs", [])
                    )
                    p.multi()
                    p.hset(key, mapping=_encode(job.model_dump(mode="json", include=set(fields))))
                    if moved:
                        p.incrby(stored_key(job.owner), moved)
                    if current["status"] != status:
                        p.hincrby(STATUS_COUNTS, current["status"], -1)
                        p.hincrby(STATUS_COUNTS, status, 1)
                    if status == "running":
                        p.sadd(RUNNING, job_id)
                    else:
                        p.srem(RUNNING, job_id)
                    if status in TERMINAL:
                        p.srem(active_key(job.owner), job_id)
                        self._append(p, job_id, "done", job.model_dump(mode="json"))
                        p.expire(events_key(job_id), self.event_retention)
                    else:
                        self._append(p, job_id, "status", {"status": status, "attempt": job.attempts, **(event or {})})
                    p.execute()
                    return job
                except redis.WatchError:
                    continue

    def append_event(self, job_id: str, kind: str, data: dict[str, Any]) -> str:
        """Append one event to the job's stream; returns its stream id."""
        return text(self._append(self.r, job_id, kind, data))

    def _append(self, target: redis.Redis | redis.client.Pipeline, job_id: str, kind: str, data: dict[str, Any]) -> Any:
        """XADD on the client (the reply: the new id) or queued on a transaction's pipeline."""
        return target.xadd(
            events_key(job_id),
            {"type": kind, "data": json.dumps(data, separators=(",", ":"))},
            maxlen=self.stream_maxlen,
            approximate=True,
        )

    def add_attempt(self, job_id: str) -> int:
        """Count a worker start of the job (kept in the record as `attempts`)."""
        # JSON encodes an integer as its digits, so HINCRBY works on the stored field.
        return int(self.r.hincrby(record_key(job_id), "attempts", 1))

    def record_stage_seconds(self, stage: str, seconds: float) -> None:
        with self.r.pipeline(transaction=False) as p:
            p.hincrbyfloat(STAGE_SECONDS, stage, seconds)
            p.hincrby(STAGE_COUNT, stage, 1)
            p.execute()

    def delete(self, job: Job) -> bool:
        """Remove a finished job's record, event stream, flags and index entries (its
        stored files are the caller's: worker.retention). False when it was gone already
        or is not finished (a running job is canceled, never deleted)."""
        key = record_key(job.id)
        with self.r.pipeline(transaction=True) as p:
            while True:
                try:
                    p.watch(key)
                    row = p.hmget(key, HELD_FIELDS)
                    status = row[0]
                    if status is None or json.loads(status) not in TERMINAL:
                        return False
                    held = _held_raw(row)
                    p.multi()
                    p.delete(key, events_key(job.id), cancel_key(job.id))
                    p.zrem(JOBS_INDEX, job.id)
                    p.zrem(owner_index(job.owner), job.id)
                    if held:
                        p.decrby(stored_key(job.owner), held)
                    p.hincrby(STATUS_COUNTS, json.loads(status), -1)
                    p.execute()
                    return True
                except redis.WatchError:
                    continue

    def reconcile_stored(self, owner: str) -> int:
        """Set the owner's stored-bytes counter to what its job records hold (the sweeper
        does this every round, so a counter that drifted - a change made outside this
        store - is right again within a round); returns it.

        Every change of what a record holds moves the counter in its own transaction, so
        watching the counter while the records are read makes the sum and the counter
        agree: a change in between aborts the SET and the sum is taken again.
        """
        key = stored_key(owner)
        with self.r.pipeline(transaction=True) as p:
            while True:
                try:
                    p.watch(key)
                    before = p.get(key)
                    ids = p.zrange(owner_index(owner), 0, -1)
                    with self.r.pipeline(transaction=False) as reads:
                        for raw in ids:
                            # without withscores the reply is members only; redis-py's type adds (member, score) pairs
                            reads.hmget(record_key(text(raw)), HELD_FIELDS)  # type: ignore[arg-type]
                        total = sum(_held_raw(row) for row in reads.execute())
                    p.multi()
                    p.set(key, total)
                    p.execute()
                    if before is not None and int(before) != total:
                        log.warning("stored bytes of key %s were %s, its jobs hold %d; corrected", owner, before, total)
                    return total
                except redis.WatchError:
                    continue

    def request_cancel(self, job_id: str) -> None:
        self.r.set(cancel_key(job_id), "1", ex=self.event_retention)

    def cancel_requested(self, job_id: str) -> bool:
        return bool(self.r.exists(cancel_key(job_id)))


async def get_job_async(client: aioredis.Redis, job_id: str) -> Job | None:
    """`JobStore.get` on an asyncio client: the API's most frequent read, without a thread."""
    return _decode(await client.hgetall(record_key(job_id)) if is_job_id(job_id) else {})


def _decode(raw: Mapping[bytes | str, bytes | str] | Mapping[bytes, bytes]) -> Job | None:
    if not raw:
        return None
    return Job.model_validate({text(k): json.loads(v) for k, v in raw.items()})


def _jsonable(value: Any) -> Any:
    if hasattr(value, "model_dump"):
        return value.model_dump(mode="json")
    raise TypeError(f"cannot store {type(value).__name__} in a job record")
