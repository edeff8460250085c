"""Removing finished jobs: on request (`DELETE /v1/jobs/{id}` of a finished job) and
after `PANO3D_RETENTION` seconds (the worker's sweeper calls `sweep_expired`).

A job's stored files go first, then its record, so a failure between the two leaves
a record whose files are gone (its downloads answer 404, and the next sweep or DELETE
finishes the job off) rather than files nothing points to.
"""

from __future__ import annotations

import logging
import time
from datetime import datetime

from service.jobs import JOBS_INDEX, JobStore, text
from service.schemas import TERMINAL, Job
from service.storage import Storage, job_prefix

log = logging.getLogger("pano3d.worker")
#: Jobs looked at per round of the sweeper (the oldest first).
BATCH = 500


def remove_job(jobs: JobStore, storage: Storage, job: Job) -> bool:
    """Delete a finished job's files and record; False when it is not finished (or gone)."""
    if job.status not in TERMINAL:
        return False
    storage.delete_prefix(job_prefix(job.id))
    return jobs.delete(job)


def _seconds(stamp: str) -> float:
    return datetime.fromisoformat(stamp.replace("Z", "+00:00")).timestamp()


def sweep_expired(jobs: JobStore, storage: Storage, retention: int, now: float | None = None) -> list[str]:
    """Remove the jobs that finished more than `retention` seconds ago (0: keep all);
    returns their ids.

    Only jobs created before the cut-off can have finished before it, and job ids sort
    by creation time, so the scan reads that part of the index alone (oldest first, at
    most BATCH a round).
    """
    if retention <= 0:
        return []
    cutoff = (time.time() if now is None else now) - retention
    high = f"(j_{int(cutoff * 1000):012x}"
    removed = []
    for raw in jobs.r.zrangebylex(JOBS_INDEX, "-", high, start=0, num=BATCH):
        job = jobs.get(text(raw))
        if job is None:  # an index entry without a record: nothing else to remove
            jobs.r.zrem(JOBS_INDEX, raw)
            continue
        if job.status not in TERMINAL:
            continue
        if _seconds(job.finished_at or job.updated_at) < cutoff and remove_job(jobs, storage, job):
            removed.append(job.id)
    if removed:
        log.info("retention: removed %d jobs that ended more than %d s ago", len(removed), retention)
    return removed
