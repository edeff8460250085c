"""Jobs: submit (panorama/scene upload or text), read, list, follow events, cancel.

Every route needs the caller's key (api.auth) when keys are configured; a job of
another key is answered exactly like a job that does not exist (404).
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from typing import Annotated, Any

import anyio
from fastapi import APIRouter, Depends, Header, Query, Request, Response
from fastapi.sse import EventSourceResponse, ServerSentEvent
from pydantic import BaseModel, WithJsonSchema
from starlette.concurrency import run_in_threadpool

from api.auth import caller
from api.cancel import cancel_job
from api.deps import CallerDep, JobDep, ServicesDep
from api.errors import ApiError, ErrorBody
from api.idempotency import KEY_SCHEMA
from api.submit import TextJobRequest, submit_scene, submit_text
from api.uploads import FIELDS, parse_scene_form
from service.jobs import JOB_ID_PATTERN
from service.schemas import TERMINAL, Job
from worker.events import START, is_stream_id
from worker.retention import remove_job

router = APIRouter(prefix="/v1/jobs", tags=["jobs"], dependencies=[Depends(caller)])
#: Most files one upload may carry (masks are one file per instance).
MAX_FILES = 1000

#: When each error status is answered; every error body is ErrorBody JSON.
_WHEN = {
    400: "a malformed request: an Idempotency-Key outside its pattern, an unreadable multipart body",
    401: "no API key, or not a valid one (when the service has keys)",
    404: "no such job for this API key",
    409: "the Idempotency-Key is in use by a request still running, or its job is gone; or the job cannot be "
    "canceled any more",
    413: "the request body is larger than PANO3D_MAX_BODY_BYTES, or this API key's storage quota is used up",
    415: "a file is not in an accepted format (identified by its bytes, not its name), or the body is not "
    "multipart/form-data",
    416: "the Range lies outside the file",
    422: "a parameter, field or option is invalid (the message names it), or the inputs do not fit together",
    429: "too many requests (Retry-After), or this API key has its most active jobs",
    503: "the job database, queue or file storage is not reachable, or the server is busy (Retry-After)",
    507: "the server's disk would go below its free-space reserve (PANO3D_DISK_RESERVE_BYTES; Retry-After)",
}
#: Errors every /v1 route may answer.
_COMMON = (401, 429, 503)


def errors(*statuses: int, stream: bool = False) -> dict[int | str, dict[str, Any]]:
    """OpenAPI `responses` entries of these error statuses and the common ones. Errors are
    ErrorBody JSON; on a `stream` route (whose own media type FastAPI would give them) the
    JSON content is spelled out."""
    body: dict[str, Any]
    if stream:  # the component exists: the other routes' errors use the model
        body = {"content": {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorBody"}}}}
    else:
        body = {"model": ErrorBody}
    return {s: {"description": _WHEN[s], **body} for s in sorted({*statuses, *_COMMON})}


# Optional headers and queries are documented as the strings they are (FastAPI would
# add a JSON null, which a header cannot carry), with the form the route accepts.
IdempotencyKey = Annotated[
    str | None,
    Header(
        description="makes a retried submission return the first one's job "
        "(24 h); 1-255 printable ASCII characters, e.g. a UUID"
    ),
    WithJsonSchema(KEY_SCHEMA),
]
#: A stream position: an event id (the form worker.events.is_stream_id accepts) or
#: empty, for the start; another is 422.
_STREAM_ID_SCHEMA = {"type": "string", "pattern": r"^([0-9]{1,20}-[0-9]{1,20})?$"}
_IMAGE_TYPES = "image/jpeg, image/png, image/webp, image/x-exr"
_FORM_SCHEMA = {
    "type": "object",
    "properties": {
        "panorama": {
            "type": "string",
            "format": "binary",
            "description": "equirectangular 2:1 image (JPEG, PNG, WebP, OpenEXR), at most PANO3D_MAX_IMAGE_PIXELS; "
            "repeat the field for several views of one room (each file named <view>.<ext>, with boxes keyed "
            "by view and optional poses): one fused scene",
        },
        "masks": {
            "type": "array",
            "items": {"type": "string", "format": "binary"},
            "description": "one <instance>.png per object (white inside)",
        },
        "label_map": {"type": "string", "format": "binary", "description": "instance id map PNG, 0 = background"},
        "labels": {"type": "string", "description": "JSON labels for label_map"},
        "coco": {"type": "string", "description": "COCO RLE JSON masks"},
        "boxes": {
            "type": "string",
            "description": "JSON {instance: [x0, y0, x1, y1]} box prompts; with several panoramas "
            "{view: {instance: [x0, y0, x1, y1]}}",
        },
        "poses": {
            "type": "string",
            "description": "with several panoramas only: JSON {view: 4x4 camera-to-world} (conventions section 7); "
            "without it the views are registered from the images",
        },
        "depth": {"type": "string", "format": "binary", "description": "ray-length depth: 16-bit PNG mm, .npy, .exr"},
        "scene": {"type": "string", "format": "binary", "description": "zip of a scene folder (instead of panorama)"},
        "options": {"$ref": "#/components/schemas/JobOptions"},
    },
    "additionalProperties": False,
    "oneOf": [{"required": ["panorama"]}, {"required": ["scene"]}],
}
_FORM_ENCODING = {
    "panorama": {"contentType": _IMAGE_TYPES},
    "masks": {"contentType": "image/png"},
    "label_map": {"contentType": "image/png"},
    "depth": {"contentType": "image/png, image/x-exr, application/octet-stream"},
    "scene": {"contentType": "application/zip"},
    "options": {"contentType": "application/json"},
}


class JobList(BaseModel):
    jobs: list[Job]
    next_cursor: str | None = None


def _accepted(job: Job, created: bool) -> Response:
    """The 202 answer of a submission: the job's JSON, dumped once from the model the
    submission built. (Returned as a model, FastAPI would validate it again against the
    response model, and for a sync route in a second trip to the thread pool.)"""
    headers = {"Location": job.urls.self}
    if not created:
        headers["Idempotent-Replayed"] = "true"
    return Response(job.model_dump_json(), status_code=202, headers=headers, media_type="application/json")


@router.post(
    "",
    status_code=202,
    response_model=Job,
    responses=errors(400, 409, 413, 415, 422, 507),
    summary="Submit a panorama (with masks, label map, COCO masks or boxes) or a scene zip",
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {"multipart/form-data": {"schema": _FORM_SCHEMA, "encoding": _FORM_ENCODING}},
        }
    },
)
async def create_job(
    request: Request,
    svc: ServicesDep,
    who: CallerDep,
    idempotency_key: IdempotencyKey = None,
) -> Response:
    if not request.headers.get("content-type", "").startswith("multipart/form-data"):
        raise ApiError(
            415,
            "unsupported_media_type",
            "POST /v1/jobs takes multipart/form-data with the fields "
            f"{', '.join(FIELDS)}; text-to-scene is POST /v1/jobs/text with JSON",
        )
    async with request.form(max_files=MAX_FILES, max_fields=MAX_FILES + len(FIELDS)) as form:
        job, created = await anyio.to_thread.run_sync(
            lambda: submit_scene(svc, who, parse_scene_form(form, svc.settings), idempotency_key),
            limiter=svc.submissions,
        )
    return _accepted(job, created)


@router.post(
    "/text",
    status_code=202,
    response_model=Job,
    responses=errors(400, 409, 413, 422, 507),
    summary="Text to scene: a procedural room from an English prompt, then the same pipeline",
)
async def create_text_job(
    body: TextJobRequest,
    svc: ServicesDep,
    who: CallerDep,
    idempotency_key: IdempotencyKey = None,
) -> Response:
    # On the event loop, not in the thread pool: the submission is a few hundred microseconds
    # of CPU and three short Redis round trips, less than the hop to a thread and back costs,
    # and under load the pool's threads queued for the GIL and stretched the tail latency.
    # A Redis that stops answering fails it after redis-py's socket timeout (5 s).
    job, created = submit_text(svc, who, body, idempotency_key)
    return _accepted(job, created)


@router.get("", response_model=JobList, responses=errors(422), summary="This key's jobs, newest first")
def list_jobs(
    svc: ServicesDep,
    who: CallerDep,
    limit: int = Query(20, ge=1, le=100),
    cursor: str | None = Query(None, pattern=JOB_ID_PATTERN, description="next_cursor of the previous page (a job id)"),
) -> JobList:
    jobs, next_cursor = svc.jobs.list(limit, cursor, owner=who.owner)
    return JobList(jobs=jobs, next_cursor=next_cursor)


@router.get("/{job_id}", response_model=Job, responses=errors(404), summary="One job")
async def get_job(job: JobDep) -> Job:
    return job


@router.delete(
    "/{job_id}",
    response_model=Job,
    responses={
        **errors(404, 409),
        200: {"description": "canceled"},
        202: {"model": Job, "description": "stopping (it was running)"},
        204: {"description": "deleted (it had finished)"},
    },
    summary="Cancel a queued or running job (its files go once it has stopped); delete a finished "
    "one, its files and its record",
)
def delete_job(response: Response, job: JobDep, svc: ServicesDep) -> Job | Response:
    if job.status in ("succeeded", "failed"):
        remove_job(svc.jobs, svc.storage, job)
        return Response(status_code=204)
    current, stopped = cancel_job(svc.jobs, svc.storage, job)
    response.status_code = 200 if stopped else 202
    return current


async def stream_position(  # async: no trip to the thread pool for a header check
    last_event_id: Annotated[
        str | None,
        Header(description="id of the last event received: the stream continues after it"),
        WithJsonSchema(_STREAM_ID_SCHEMA),
    ] = None,
    after: Annotated[
        str | None,
        Query(description="stream id to continue after (for clients that cannot send Last-Event-ID)"),
        WithJsonSchema(_STREAM_ID_SCHEMA),
    ] = None,
) -> str:
    """Where a stream starts; checked before the response starts, so a bad one is a 422 answer."""
    position = last_event_id or after or START
    if not is_stream_id(position):
        raise ApiError(
            422,
            "invalid_request",
            "Last-Event-ID (or after) must be the id of an event of this stream, e.g. 1700000000000-0",
        )
    return position


async def stream_slot(svc: ServicesDep, who: CallerDep) -> AsyncIterator[None]:
    """Holds one of the process's (and the key's) open-stream slots while the stream lasts."""
    async with svc.streams.admitted(who.owner):
        yield


@router.get(
    "/{job_id}/events",
    response_class=EventSourceResponse,
    responses=errors(404, 422, stream=True),
    summary="Server-Sent Events: status, progress, then done with the final job object",
)
async def job_events(
    job: JobDep,
    position: Annotated[str, Depends(stream_position)],
    _: Annotated[None, Depends(stream_slot)],
    svc: ServicesDep,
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
                        if final is not None:  # the record outlives its stream, unless deleted meanwhile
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
