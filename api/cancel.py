"""`DELETE /v1/jobs/{id}`: cancel a queued or running job.

The cancel flag goes first, so a worker starting the job from now on sees it. A queued
job is then moved to `canceled` here, only if it is still queued (a conditional
transition: when a worker has just started it, the worker's transition wins and the
flag stops it), and its stored inputs are deleted. A running job stops
cooperatively: the worker checks the flag between stages and between objects, then
deletes the job's stored files and marks it `canceled` (its `done` event follows).
A job whose record disappears meanwhile (it finished and was deleted) is answered 404,
like one that never existed.
"""

from __future__ import annotations

from api.errors import ApiError, not_found
from service.jobs import JobStore, now_iso
from service.schemas import Job
from service.storage import Storage, job_prefix


def cancel_job(jobs: JobStore, storage: Storage, job: Job) -> tuple[Job, bool]:
    """(job, stopped): stopped is False while a running job has yet to stop. `job` is the
    record as the request read it; the store may have moved on since."""
    _check_cancelable(job)
    if job.status == "canceled":
        return job, True
    jobs.request_cancel(job.id)
    try:
        canceled = jobs.transition(job.id, "canceled", expect={"queued"}, finished_at=now_iso())
    except KeyError:  # the record is gone: the job ended and was deleted since the request read it
        raise _gone(job) from None
    if canceled is not None:
        storage.delete_prefix(job_prefix(job.id))
        return canceled, True
    current = jobs.get(job.id)  # a worker has started it (or it ended meanwhile)
    if current is None:
        raise _gone(job)
    _check_cancelable(current)
    if current.status == "running":
        jobs.append_event(
            job.id,
            "status",
            {
                "status": "running",
                "attempt": current.attempts,
                "message": "cancel requested: the job stops after its current stage or object",
            },
        )
    return current, current.status == "canceled"


def _gone(job: Job) -> ApiError:
    return not_found(f"no job {job.id!r}")


def _check_cancelable(job: Job) -> None:
    if job.status in ("succeeded", "failed"):
        raise ApiError(409, "not_cancelable", f"job {job.id} has already {job.status}; there is nothing to cancel")
