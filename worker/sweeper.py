"""Finding jobs whose worker vanished.

A running job's worker renews the job's lease (worker.lease). When a worker dies
with its job - SIGKILL, out of memory, a lost machine - nothing acknowledges or
requeues the Celery message before its visibility timeout (hours, longer than any
job), so without this the job would stay `running` that long. Every worker's main
process sweeps when it starts and then every `lease_ttl` seconds:
- a running job whose lease lapsed (or whose lease holder process is gone from this
  machine, worker.lease) goes back to `queued` with a new message (it
  resumes from its checkpoints where the work area is shared), or fails with
  `worker_lost` once it has used up `max_attempts`;
- a queued job that has no message in the broker (its message was lost: Redis failed
  to save, an API died between the record and the message) gets a new one once it has
  been queued `lease_ttl` seconds, so no accepted job waits forever; a duplicate
  message is harmless (a delivery of a running or finished job does nothing);
- an owner's active-job set loses ids that have no job record (an API process that
  died between reserving a slot and creating the job), so a key never stays locked out;
- finished jobs older than `retention` are removed, files and record (worker.retention);
- each owner's stored-bytes counter (the storage quota's) is set again from its job
  records (`JobStore.reconcile_stored`), so a counter that drifted is right a round later.
The sweeper takes the job's lease while it does this, so two sweepers (or a worker
picking up a redelivery) never recover the same job twice.
"""

from __future__ import annotations

import logging
import shutil
import threading
import time
from datetime import datetime

import redis
from celery import Celery

from service.jobs import PREFIX, RUNNING, JobStore, lease_key, now_iso, record_key, text
from service.schemas import JobError
from service.settings import Settings
from service.storage import StorageError, make_storage
from worker.lease import Lease, holder_name
from worker.queue import CPU_QUEUE, GPU_QUEUE, RUN_JOB
from worker.retention import sweep_expired

log = logging.getLogger("pano3d.worker")
#: Kombu's Redis transport: the list of each queue (and its priority lists) and the
#: hash of delivered, not yet acknowledged messages.
_PRIORITY_SUFFIXES = ("", "\x06\x163", "\x06\x166", "\x06\x169")
_UNACKED = "unacked"


class Sweeper:
    def __init__(self, settings: Settings, app: Celery):
        self.settings = settings
        self.app = app
        self.client = redis.Redis.from_url(settings.redis_url)
        self.jobs = JobStore(self.client, settings.event_stream_maxlen, settings.event_retention)
        self.storage = make_storage(settings)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="pano3d-sweeper", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)

    def _loop(self) -> None:
        # The first round runs at once: a worker started after a crash recovers the
        # crashed one's jobs as soon as their leases have lapsed.
        while True:
            try:
                self.sweep()
            except redis.RedisError as exc:  # Redis away for a moment: the next round tries again
                log.warning("sweeping for lost jobs failed: %s", exc)
            try:
                sweep_expired(self.jobs, self.storage, self.settings.retention)
            except (redis.RedisError, StorageError, OSError) as exc:  # away for a moment: next round
                log.warning("removing expired jobs failed: %s", exc)
            if self._stop.wait(self.settings.lease_ttl):
                return

    def sweep(self) -> list[str]:
        """Recover every running job without a lease; returns their ids."""
        recovered = []
        for raw in self.client.smembers(RUNNING):
            job_id = text(raw)
            lease = Lease(self.client, job_id, self.settings.lease_ttl, holder_name("sweeper"))
            if not lease.acquire():
                continue  # a live worker (or another sweeper) holds it
            try:
                if self._recover(job_id, lease.took_over):
                    recovered.append(job_id)
            finally:
                lease.release()
        recovered += self._requeue_orphans()
        self._prune_active()
        self._reconcile_stored()
        return recovered

    def _broker_messages(self) -> list[bytes]:
        """Every message waiting in a job queue or delivered and not yet acknowledged."""
        raw = [
            m
            for q in (CPU_QUEUE, GPU_QUEUE)
            for suffix in _PRIORITY_SUFFIXES
            for m in self.client.lrange(q + suffix, 0, -1)
        ]
        return [m if isinstance(m, bytes) else m.encode() for m in (*raw, *self.client.hvals(_UNACKED))]

    def _requeue_orphans(self) -> list[str]:
        """Send a new message for each queued job the broker holds none for."""
        grace = self.settings.lease_ttl
        waiting = []
        for key in self.client.scan_iter(match=f"{PREFIX}owner:*:active", count=100):
            for raw in self.client.smembers(key):
                job = self.jobs.get(text(raw))
                if job is not None and job.status == "queued" and _age(job.updated_at) > grace:
                    waiting.append(job)
        if not waiting:
            return []
        messages = b"\n".join(self._broker_messages())
        requeued = []
        for job in waiting:
            if job.id.encode() in messages or self.client.exists(lease_key(job.id)):
                continue
            # Two sweepers may see the same orphan; one sends (the marker lasts one grace period).
            if not self.client.set(f"{record_key(job.id)}:requeued", 1, nx=True, ex=max(1, int(grace))):
                continue
            if (
                self.jobs.transition(
                    job.id,
                    "queued",
                    expect={"queued"},
                    event={"message": "its queue message was lost (the broker failed to save?); queued again"},
                )
                is None
            ):
                continue
            self.app.send_task(RUN_JOB, args=[job.id], queue=job.queue)
            log.warning("job %s was queued without a queue message; sent a new one", job.id)
            requeued.append(job.id)
        return requeued

    def _recover(self, job_id: str, holder_gone: bool) -> bool:
        job = self.jobs.get(job_id)
        if job is None:
            self.client.srem(RUNNING, job_id)
            return False
        ttl = self.settings.lease_ttl
        why = "its process is gone" if holder_gone else f"no lease renewal for {ttl:g} s"
        if job.attempts >= self.settings.max_attempts:
            failed = self.jobs.transition(
                job_id,
                "failed",
                expect={"running"},
                finished_at=now_iso(),
                error=JobError(
                    code="worker_lost",
                    retryable=True,
                    message=f"the job's worker stopped answering ({why}) in each of its "
                    f"{job.attempts} attempts (killed, or out of memory?); submit it again, with fewer "
                    "objects or a smaller panorama if it keeps failing",
                ),
            )
            if failed is not None:
                shutil.rmtree(self.settings.work_dir / job_id, ignore_errors=True)
                log.warning("job %s failed: its worker was lost %d times", job_id, job.attempts)
            return failed is not None
        queued = self.jobs.transition(
            job_id,
            "queued",
            expect={"running"},
            event={"message": f"its worker stopped answering ({why}); queued again"},
        )
        if queued is None:
            return False
        self.app.send_task(RUN_JOB, args=[job_id], queue=job.queue)
        log.warning("job %s lost its worker; queued again (attempt %d was the last)", job_id, job.attempts)
        return True

    def _prune_active(self) -> None:
        for key in self.client.scan_iter(match=f"{PREFIX}owner:*:active", count=100):
            for raw in self.client.smembers(key):
                if not self.client.exists(record_key(text(raw))):
                    self.client.srem(key, raw)

    def _reconcile_stored(self) -> None:
        owners = set()
        for suffix in ("jobs", "stored"):  # a counter whose jobs are all gone is reconciled (to 0) too
            pattern = f"{PREFIX}owner:*:{suffix}"
            for key in self.client.scan_iter(match=pattern, count=100):
                owners.add(text(key)[len(PREFIX) + len("owner:") : -len(suffix) - 1])
        for owner in owners:
            self.jobs.reconcile_stored(owner)


def _age(stamp: str) -> float:
    """Seconds since an ISO 8601 UTC time stamp of a job record."""
    return time.time() - datetime.fromisoformat(stamp.replace("Z", "+00:00")).timestamp()
