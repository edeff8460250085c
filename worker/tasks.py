"""The Celery task. Kept light at import: the worker's main process imports this
module, and the pipeline (torch included) must load only in the forked children."""

from __future__ import annotations

from worker.celery_app import app
from worker.queue import RUN_JOB


@app.task(name=RUN_JOB, ignore_result=False)  # type: ignore[untyped-decorator]  # celery ships no type information
def run_job(job_id: str) -> dict[str, str]:
    """Run one job; its state is in the job record, the result only says how it ended."""
    from worker.context import context
    from worker.runjob import execute

    return {"job_id": job_id, "status": execute(job_id, context())}
