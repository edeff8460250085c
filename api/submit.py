"""Creating jobs: validate options, store inputs, write the record, queue the task.

A job belongs to the caller's key (`owner`). Before anything is stored the key's storage
quota is checked (api.quota) and the job takes one of
the key's active-job slots (at most `max_active_jobs` queued or running, else 429), both
in one Redis script (`JobStore.admit`); a job that is then not created gives its slot back.
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Callable
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, GetJsonSchemaHandler, RootModel
from pydantic.json_schema import JsonSchemaValue
from pydantic_core import CoreSchema

from api.auth import Caller
from api.errors import ApiError
from api.idempotency import IdempotencyStore
from api.options import checked_config
from api.quota import quota_exceeded
from api.services import Services
from api.uploads import SceneUpload, non_finite
from pipeline.config import PipelineConfig
from pipeline.errors import Pano3DError
from service.jobs import CAPPED, QUOTA
from service.schemas import InputFile, Job, JobError, TextRequestInfo
from service.storage import check_free_space, job_key
from worker.queue import RUN_JOB

log = logging.getLogger("pano3d.api")
#: Retry-After (seconds) when a key has its maximum of active jobs: about a short job's run time.
ACTIVE_RETRY_AFTER = 10
#: Longest prompt, in characters.
MAX_PROMPT = 2000


class JobOptions(RootModel[dict[str, Any]]):
    """A job's `options`: pipeline config overrides, any subset of PipelineConfig.

    Taken as the mapping the client sent (it is stored and fingerprinted as sent) and
    checked by `api.options.checked_config`, which answers a bad key, a value out of
    range or a server path with 422 `invalid_options`. Its JSON schema, the one the
    OpenAPI document shows, is PipelineConfig's with its bounds, less the settings that
    only the server's configuration may set (`pipeline.config.SERVER_PATH`).
    """

    @classmethod
    def __get_pydantic_json_schema__(cls, core_schema: CoreSchema, handler: GetJsonSchemaHandler) -> JsonSchemaValue:
        schema = handler(PipelineConfig.__pydantic_core_schema__)
        for section in handler.resolve_ref_schema(schema)["properties"].values():
            if "$ref" in section:
                fields = handler.resolve_ref_schema(section)["properties"]
                for name in [n for n, f in fields.items() if f.get("x-server-path")]:
                    del fields[name]
        schema.update(
            title="JobOptions",
            description="pipeline config overrides (see `pano3d info` and docs/service.md); unknown keys are refused",
        )
        return schema


class TextJobRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    prompt: str = Field(min_length=1, max_length=MAX_PROMPT, description="English description of the room")
    seed: int = Field(0, ge=0, le=2**31 - 1, description="same prompt and seed, same room")
    size: int = Field(512, ge=128, le=2048, description="height of the generated panorama in pixels (width 2x)")
    options: JobOptions = Field(default_factory=lambda: JobOptions({}), description="pipeline config overrides")


def check_prompt(prompt: str) -> None:
    """422 for a prompt that names nothing the procedural generator can place."""
    from pipeline.synth.text import layout_from_text

    try:
        layout = layout_from_text(prompt)
    except Pano3DError as exc:
        raise ApiError(422, "invalid_prompt", str(exc)) from None
    if not layout.objects:
        raise ApiError(
            422,
            "invalid_prompt",
            f"the prompt names a {layout.room_type} but no furniture; add objects, e.g. "
            "'a bedroom with a double bed and two nightstands'",
        )


def submit_scene(svc: Services, who: Caller, upload: SceneUpload, idempotency_key: str | None) -> tuple[Job, bool]:
    """(job, created) for a panorama or scene-zip upload."""
    job = svc.jobs.new(
        kind="panorama",
        queue=upload.queue,
        options=upload.options,
        owner=who.owner,
        inputs=[InputFile(slot=p.slot, filename=p.filename, stored_as=p.stored_as, size=p.size) for p in upload.parts],
    )

    def store() -> None:  # the job's record does not exist yet: nothing reads these keys
        for p in upload.parts:
            svc.storage.put_new(job_key(job.id, "inputs", p.stored_as), p.data)

    return _submit(
        svc, who, job, "scene:" + upload.fingerprint, idempotency_key, store, need=sum(p.size for p in upload.parts)
    )


def check_diffusion(config: PipelineConfig) -> None:
    """422 before queueing when this server cannot run `text.backend=diffusion`: its model
    folder is missing, or the segmenter that must find the objects cannot run."""
    from pipeline import registry
    from pipeline.backends import PANORAMA_DIFFUSION

    if not registry.weight_path(PANORAMA_DIFFUSION).exists():
        raise ApiError(
            422,
            "invalid_options",
            f"text.backend=diffusion cannot run on this server: its model ({PANORAMA_DIFFUSION.source}) is not "
            "installed (`pano3d models` on the server lists it; docs/models.md)",
        )
    found = registry.get("segment", config.segment.backend).available()
    if not found.ok:
        raise ApiError(
            422,
            "invalid_options",
            f"text.backend=diffusion needs segment.backend={config.segment.backend} to find the objects, and it "
            "cannot run on this server (`pano3d models` on the server lists its models; docs/models.md)",
        )


def submit_text(svc: Services, who: Caller, request: TextJobRequest, idempotency_key: str | None) -> tuple[Job, bool]:
    """(job, created) for a text-to-scene request."""
    where = non_finite(request.options.root)
    if where:
        raise ApiError(422, "invalid_options", f"options.{where} is NaN or infinite; JSON numbers must be finite")
    config, queue = checked_config(request.options.root)
    if config.text.backend == "procedural":  # a diffusion model takes any prompt
        check_prompt(request.prompt)
    else:
        check_diffusion(config)
    body = json.dumps(request.model_dump(mode="json"), sort_keys=True)
    text = TextRequestInfo(prompt=request.prompt, seed=request.seed, size=request.size)
    job = svc.jobs.new(kind="text", queue=queue, options=request.options.root, text=text, owner=who.owner)
    return _submit(svc, who, job, "text:" + hashlib.sha256(body.encode()).hexdigest(), idempotency_key, lambda: None)


def _submit(
    svc: Services,
    who: Caller,
    job: Job,
    fingerprint: str,
    idempotency_key: str | None,
    store: Callable[[], None],
    need: int = 0,
) -> tuple[Job, bool]:
    idempotency = IdempotencyStore(svc.redis, svc.settings.idempotency_ttl, who.owner)
    with idempotency.claim(idempotency_key, fingerprint) as existing:
        if existing is not None:
            return _existing(svc, existing), False
        # The data folder holds the stored files, the work areas and the embedded Redis: a
        # new job is accepted only while its files leave the reserve free.
        check_free_space(svc.settings.data_dir, need, svc.settings.disk_reserve_bytes, "this job's files")
        cap, quota, incoming = svc.settings.max_active_jobs, svc.settings.quota_bytes, sum(i.size for i in job.inputs)
        answer, used = svc.jobs.admit(who.owner, job.id, cap, quota, incoming)
        if answer == QUOTA:
            raise quota_exceeded(used, quota, incoming)
        if answer == CAPPED:
            raise ApiError(
                429,
                "too_many_active_jobs",
                f"this API key has {cap} jobs queued or running, the most it may; wait until one ends "
                "(follow its events) or cancel one (DELETE /v1/jobs/{id})",
                {"Retry-After": str(ACTIVE_RETRY_AFTER)},
            )
        try:
            store()
            svc.jobs.create(job)
        except BaseException:
            svc.jobs.release_active(who.owner, job.id)
            raise
        _enqueue(svc, job)
        idempotency.remember(idempotency_key, fingerprint, job.id)
        return job, True


def _existing(svc: Services, job_id: str) -> Job:
    job = svc.jobs.get(job_id)
    if job is None:  # the record was deleted while the key was still remembered
        raise ApiError(
            409, "idempotency_key_stale", "the job this Idempotency-Key created no longer exists; use a new key"
        )
    return job


def _enqueue(svc: Services, job: Job) -> None:
    try:
        # The worker declares its queues; declaring them again and the args' saferepr for
        # the message headers were a fifth of the enqueue's CPU.
        svc.celery.send_task(
            RUN_JOB, args=[job.id], queue=job.queue, declare=[], argsrepr=repr([job.id]), kwargsrepr="{}"
        )
    except Exception as exc:  # broker down between the record and the message
        log.warning("queueing job %s failed: %s", job.id, exc)
        svc.jobs.transition(
            job.id,
            "failed",
            error=JobError(
                code="unavailable", retryable=True, message="the job could not be queued (broker unreachable); retry"
            ),
        )
        raise ApiError(
            503, "unavailable", "the job queue (Redis) is not reachable; try again shortly", {"Retry-After": "5"}
        ) from None
