"""`DELETE /v1/jobs/{id}`: cancel a queued or running job.

The cancel flag goes first, so a worker starting the job from now on sees it. A queued
job is then moved to `canceled` here, only if it is still queued (a conditional
transition: when a worker has just started it, the worker's transition wins and the
flag stops it), and its stored inputs are deleted. A running job stops
cooperatively: the worker checks the flag between stages and between objects, then
deletes the job's stored files and marks it `canceled` (its `done` event follows).
"""

from __future__ import annotations

from api.errors import ApiError
from api.services import Services
from worker.jobs import now_iso
from worker.schemas import Job
from worker.storage import job_prefix


def cancel_job(svc: Services, job: Job) -> tuple[Job, bool]:
    """(job, stopped): stopped is False while a running job has yet to stop."""
    _check_cancelable(job)
    if job.status == "canceled":
        return job, True
    svc.jobs.request_cancel(job.id)
    canceled = svc.jobs.transition(job.id, "canceled", expect={"queued"}, finished_at=now_iso())
    if canceled is not None:
        svc.storage.delete_prefix(job_prefix(job.id))
        return canceled, True
    current = svc.jobs.get(job.id)  # a worker has started it (or it ended meanwhile)
    _check_cancelable(current)
    if current.status == "running":
        svc.jobs.append_event(
            job.id,
            "status",
            {
                "status": "running",
                "attempt": current.attempts,
                "message": "cancel requested: the job stops after its current stage or object",
            },
        )
    return current, current.status == "canceled"


def _check_cancelable(job: Job) -> None:
    if job.status in ("succeeded", "failed"):
        raise ApiError(409, "not_cancelable", f"job {job.id} has already {job.status}; there is nothing to cancel")
