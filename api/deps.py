"""The routes' FastAPI dependencies as `Annotated` aliases, so that a route names what
it needs by type (`svc: ServicesDep`, `who: CallerDep`, `job: JobDep`) and the
`Depends(...)` behind each is written once, here."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends

from api.auth import Caller, caller
from api.errors import not_found
from api.services import Services, services
from service.jobs import get_job_async
from service.schemas import Job

#: The app's Services (settings, Redis, storage, the job store, limits).
ServicesDep = Annotated[Services, Depends(services)]
#: The caller's key (api.auth; anonymous without keys), after the rate limit.
CallerDep = Annotated[Caller, Depends(caller)]


async def existing_job(job_id: str, svc: ServicesDep, who: CallerDep) -> Job:
    """The path's job, if it exists and belongs to the caller's key (404 otherwise: another
    key's job does not exist for this one)."""
    job = await get_job_async(svc.aredis, job_id)
    if job is None or job.owner != who.owner:
        raise not_found(f"no job {job_id!r}")
    return job


#: The job named by the path's `job_id` (existing_job).
JobDep = Annotated[Job, Depends(existing_job)]
