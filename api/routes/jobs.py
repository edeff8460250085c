"""Jobs: submit (panorama/scene upload or text), read, list, follow events, cancel.

Every route needs the caller's key (api.auth) when keys are configured; a job of
another key is answered exactly like a job that does not exist (404).
"""

from __future__ import annotations

from collections.abc import AsyncIterator

from fastapi import APIRouter, Depends, Header, Query, Request, Response
from fastapi.sse import EventSourceResponse, ServerSentEvent
from pydantic import BaseModel
from starlette.concurrency import run_in_threadpool

from api.auth import Caller, caller
from api.cancel import cancel_job
from api.errors import ApiError, ErrorBody, not_found
from api.services import Services, services
from api.submit import TextJobRequest, submit_scene, submit_text
from api.uploads import FIELDS, parse_scene_form
from worker.events import START, is_stream_id
from worker.jobs import get_job_async, is_job_id
from worker.retention import remove_job
from worker.schemas import TERMINAL, Job

router = APIRouter(prefix="/v1/jobs", tags=["jobs"], dependencies=[Depends(caller)])
_ERRORS = {s: {"model": ErrorBody} for s in (400, 401, 404, 409, 413, 415, 422, 429, 503)}
#: Most files one upload may carry (masks are one file per instance).
MAX_FILES = 1000

_FORM_SCHEMA = {
    "type": "object",
    "properties": {
        "panorama": {"type": "string", "format": "binary", "description": "equirectangular 2:1 image (JPEG, PNG, "
                     "WebP, OpenEXR), at most PANO3D_MAX_IMAGE_PIXELS"},
        "masks": {"type": "array", "items": {"type": "string", "format": "binary"},
                  "description": "one <instance>.png per object (white inside)"},
        "label_map": {"type": "string", "format": "binary", "description": "instance id map PNG, 0 = background"},
        "labels": {"type": "string", "description": "JSON labels for label_map"},
        "coco": {"type": "string", "description": "COCO RLE JSON masks"},
        "boxes": {"type": "string", "description": "JSON {instance: [x0, y0, x1, y1]} box prompts"},
        "depth": {"type": "string", "format": "binary", "description": "ray-length depth: 16-bit PNG mm, .npy, .exr"},
        "scene": {"type": "string", "format": "binary", "description": "zip of a scene folder (instead of panorama)"},
        "options": {"type": "string", "description": "JSON pipeline config overrides, e.g. {\"seed\": 1}"},
    },
}


class JobList(BaseModel):
    jobs: list[Job]
    next_cursor: str | None = None


def _accepted(response: Response, job: Job, created: bool) -> Job:
    response.headers["Location"] = job.urls.self
    if not created:
        response.headers["Idempotent-Replayed"] = "true"
    return job


@router.post("", status_code=202, response_model=Job, responses=_ERRORS,
             summary="Submit a panorama (with masks, label map, COCO masks or boxes) or a scene zip",
             openapi_extra={"requestBody": {"required": True, "content": {
                 "multipart/form-data": {"schema": _FORM_SCHEMA}}}})
async def create_job(request: Request, response: Response, svc: Services = Depends(services),
                     who: Caller = Depends(caller), idempotency_key: str | None = Header(None)) -> Job:
    if not request.headers.get("content-type", "").startswith("multipart/form-data"):
        raise ApiError(415, "unsupported_media_type", "POST /v1/jobs takes multipart/form-data with the fields "
                       f"{', '.join(FIELDS)}; text-to-scene is POST /v1/jobs/text with JSON")
    async with request.form(max_files=MAX_FILES, max_fields=MAX_FILES + len(FIELDS)) as form:
        upload = await run_in_threadpool(parse_scene_form, form, svc.settings)
        job, created = await run_in_threadpool(submit_scene, svc, who, upload, idempotency_key)
    return _accepted(response, job, created)


@router.post("/text", status_code=202, response_model=Job, responses=_ERRORS,
             summary="Text to scene: a procedural room from an English prompt, then the same pipeline")
def create_text_job(body: TextJobRequest, response: Response, svc: Services = Depends(services),
                    who: Caller = Depends(caller), idempotency_key: str | None = Header(None)) -> Job:
    job, created = submit_text(svc, who, body, idempotency_key)
    return _accepted(response, job, created)


@router.get("", response_model=JobList, responses=_ERRORS, summary="This key's jobs, newest first")
def list_jobs(svc: Services = Depends(services), who: Caller = Depends(caller), limit: int = Query(20, ge=1, le=100),
              cursor: str | None = Query(None, description="next_cursor of the previous page")) -> JobList:
    if cursor is not None and not is_job_id(cursor):
        raise ApiError(422, "invalid_request", "cursor must be the next_cursor of a previous page")
    jobs, next_cursor = svc.jobs.list(limit, cursor, owner=who.owner)
    return JobList(jobs=jobs, next_cursor=next_cursor)


async def existing_job(job_id: str, svc: Services = Depends(services), who: Caller = Depends(caller)) -> Job:
    job = await get_job_async(svc.aredis, job_id)
    if job is None or job.owner != who.owner:  # another key's job does not exist for this one
        raise not_found(f"no job {job_id!r}")
    return job


@router.get("/{job_id}", response_model=Job, responses=_ERRORS, summary="One job")
async def get_job(job: Job = Depends(existing_job)) -> Job:
    return job


@router.delete("/{job_id}", response_model=Job, responses={**_ERRORS, 200: {"description": "canceled"},
                                                           202: {"description": "stopping (it was running)"},
                                                           204: {"description": "deleted (it had finished)"}},
               summary="Cancel a queued or running job (its files go once it has stopped); delete a finished "
                       "one, its files and its record")
def delete_job(response: Response, job: Job = Depends(existing_job), svc: Services = Depends(services)) -> Response:
    if job.status in ("succeeded", "failed"):
        remove_job(svc.jobs, svc.storage, job)
        return Response(status_code=204)
    current, stopped = cancel_job(svc, job)
    response.status_code = 200 if stopped else 202
    return current


def stream_position(last_event_id: str | None = Header(None),
                    after: str | None = Query(None, description="stream id to continue after (for clients that "
                                                                "cannot send Last-Event-ID)")) -> str:
    """Where a stream starts; checked before the response starts, so a bad one is a 422 answer."""
    position = last_event_id or after or START
    if not is_stream_id(position):
        raise ApiError(422, "invalid_request", "Last-Event-ID (or after) must be the id of an event of this stream, "
                       "e.g. 1700000000000-0")
    return position


async def stream_slot(svc: Services = Depends(services), who: Caller = Depends(caller)) -> AsyncIterator[None]:
    """Holds one of the process's (and the key's) open-stream slots while the stream lasts."""
    async with svc.streams.admitted(who.owner):
        yield


@router.get("/{job_id}/events", response_class=EventSourceResponse, responses=_ERRORS,
            summary="Server-Sent Events: status, progress, then done with the final job object")
async def job_events(job: Job = Depends(existing_job), position: str = Depends(stream_position),
                     _: None = Depends(stream_slot), svc: Services = Depends(services)
                     ) -> AsyncIterator[ServerSentEvent]:
    block_ms = int(svc.settings.sse_keepalive * 1000)
    while True:
        batch = await svc.events.read(job.id, position, block_ms)
        if not batch:
            # A terminal status and its done event are written in one transaction, so
            # one more read after seeing the status cannot miss the done event.
            if await svc.events.status(job.id) in TERMINAL:
                batch = await svc.events.read(job.id, position)
                if not batch:
                    if not await svc.events.stream_exists(job.id):  # expired: still end with the job
                        final = await run_in_threadpool(svc.jobs.get, job.id)
                        yield ServerSentEvent(event="done", raw_data=final.model_dump_json())
                    return
            else:
                yield ServerSentEvent(comment="keep-alive")
                continue
        for event in batch:
            yield ServerSentEvent(id=event.id, event=event.type, raw_data=event.data)
            position = event.id
            if event.type == "done":
                return
