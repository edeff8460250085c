"""Downloading a job's outputs, with ETag and byte ranges.

The name in the URL is only looked up in the job's list of outputs; the storage key
comes from that entry, so no URL text ever reaches the storage layer.
"""

from __future__ import annotations

from fastapi import APIRouter, Depends, Header, Request
from fastapi.responses import RedirectResponse, Response, StreamingResponse

from api.auth import caller
from api.deps import JobDep, ServicesDep
from api.errors import ApiError, not_found
from api.ranges import parse_range
from api.routes.jobs import errors
from service.schemas import OutputFile
from service.storage import NotFound, job_key
from worker.outputs import MEDIA_TYPES, ZIP_NAME, build_scene_zip, content_type

router = APIRouter(prefix="/v1/jobs", tags=["files"], dependencies=[Depends(caller)])


_PATH = "/{job_id}/files/{name:path}"
_FILE = {t: {"schema": {"type": "string", "format": "binary"}} for t in MEDIA_TYPES}
_RESPONSES = {
    **errors(404, 416),
    200: {"description": "the file, with the media type of its name", "content": _FILE},
    206: {"description": "the requested byte range (Content-Range)", "content": _FILE},
    304: {"description": "the client's copy (If-None-Match) is current"},
    307: {"description": "S3 storage: a short-lived presigned URL of the file"},
}


@router.head(_PATH, include_in_schema=False)
@router.get(
    _PATH,
    response_class=Response,
    responses=_RESPONSES,
    summary="A stored output: scene.glb, scene.ply, transforms.json, objects/<name>.glb, preview/*.png, "
    "scene.zip (made on its first download; HEAD, Range, If-Range and If-None-Match supported)",
)
def get_file(
    name: str,
    request: Request,
    job: JobDep,
    svc: ServicesDep,
    byte_range: str | None = Header(
        None,
        alias="Range",
        description="one byte range: bytes=FIRST-LAST, bytes=FIRST- or bytes=-SUFFIX (others: the whole file)",
    ),
    if_range: str | None = Header(None, description="an ETag: the range only if the file still has it"),
    if_none_match: str | None = Header(None, description="ETags of the client's copy: 304 if current"),
) -> Response:
    output = next((o for o in job.outputs if o.name == name), None)
    if output is None and name == ZIP_NAME and job.status == "succeeded":
        build_scene_zip(job.id, job.outputs, svc.storage)  # made by its first download, then kept
        output = OutputFile(name=ZIP_NAME, size=0, sha256="", content_type=content_type(ZIP_NAME), url="")
    if output is None:
        if job.status != "succeeded":
            raise not_found(f"job {job.id} is {job.status}; its files appear when it has succeeded")
        raise not_found(
            f"job {job.id} has no file {name!r}; it has {', '.join(o.name for o in job.outputs)} "
            f"and {ZIP_NAME} (all of them)"
        )
    key = job_key(job.id, "outputs", output.name)
    try:
        info = svc.storage.stat(key)
    except NotFound:
        raise ApiError(404, "not_found", f"file {name!r} of job {job.id} is gone from storage") from None
    filename = output.name.rsplit("/", 1)[-1]
    direct = svc.storage.url(key, filename, output.content_type)
    if direct is not None:
        return RedirectResponse(direct, status_code=307)
    headers = {
        "ETag": info.etag,
        "Accept-Ranges": "bytes",
        "Cache-Control": "private, max-age=3600",
        "Content-Disposition": f'attachment; filename="{filename}"',
    }
    if {info.etag, "*"} & _etags(if_none_match):
        return Response(status_code=304, headers=headers)
    wanted = byte_range
    if if_range not in (None, info.etag):
        wanted = None  # the client's copy is of another version: send it all
    span = parse_range(wanted, info.size)
    first, last = span if span is not None else (0, info.size - 1)
    headers["Content-Length"] = str(last - first + 1)
    status = 200
    if span is not None:
        status = 206
        headers["Content-Range"] = f"bytes {first}-{last}/{info.size}"
    if request.method == "HEAD":
        return Response(status_code=status, headers=headers, media_type=output.content_type)
    body = svc.storage.stream(key, first, last) if info.size else iter(())
    return StreamingResponse(body, status_code=status, headers=headers, media_type=output.content_type)


def _etags(header: str | None) -> set[str]:
    if not header:
        return set()
    return {t.strip().removeprefix("W/") for t in header.split(",")}
