"""Creating jobs: validate options, store inputs, write the record, queue the task."""

from __future__ import annotations

import hashlib
import json
import logging
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from api.errors import ApiError
from api.idempotency import IdempotencyStore
from api.services import Services
from api.uploads import SceneUpload
from pipeline.config import PipelineConfig, config_from_dict
from pipeline.errors import Pano3DError
from worker.queue import RUN_JOB, queue_for
from worker.schemas import InputFile, Job, JobError, TextRequestInfo
from worker.storage import job_key

log = logging.getLogger("pano3d.api")


class TextJobRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    prompt: str = Field(min_length=1, max_length=2000, description="English description of the room")
    seed: int = Field(0, ge=0, le=2**31 - 1, description="same prompt and seed, same room")
    size: int = Field(512, ge=128, le=2048, description="height of the generated panorama in pixels (width 2x)")
    options: dict[str, Any] = Field(default_factory=dict, description="pipeline config overrides")


def checked_config(options: dict[str, Any]) -> tuple[PipelineConfig, str]:
    """The pipeline config of `options` and the queue it needs, or a 422."""
    try:
        config = config_from_dict(options)
        return config, queue_for(config)
    except Pano3DError as exc:
        raise ApiError(422, "invalid_options", str(exc)) from None


def check_prompt(prompt: str) -> None:
    """422 for a prompt that names nothing the procedural generator can place."""
    from pipeline.synth.text import layout_from_text

    try:
        layout = layout_from_text(prompt)
    except Pano3DError as exc:
        raise ApiError(422, "invalid_prompt", str(exc)) from None
    if not layout.objects:
        raise ApiError(422, "invalid_prompt",
                       f"the prompt names a {layout.room_type} but no furniture; add objects, e.g. "
                       "'a bedroom with a double bed and two nightstands'")


def submit_scene(svc: Services, upload: SceneUpload, idempotency_key: str | None) -> tuple[Job, bool]:
    """(job, created) for a panorama or scene-zip upload."""
    _, queue = checked_config(upload.options)
    fingerprint = "scene:" + upload.fingerprint
    store = IdempotencyStore(svc.redis, svc.settings.idempotency_ttl)
    with store.claim(idempotency_key, fingerprint) as existing:
        if existing is not None:
            return _existing(svc, existing), False
        job = svc.jobs.new(kind="panorama", queue=queue, options=upload.options,
                           inputs=[InputFile(slot=p.slot, filename=p.filename, stored_as=p.stored_as, size=p.size)
                                   for p in upload.parts])
        for p in upload.parts:
            svc.storage.put(job_key(job.id, "inputs", p.stored_as), p.data)
        _enqueue(svc, job)
        store.remember(idempotency_key, fingerprint, job.id)
        return job, True


def submit_text(svc: Services, request: TextJobRequest, idempotency_key: str | None) -> tuple[Job, bool]:
    """(job, created) for a text-to-scene request."""
    _, queue = checked_config(request.options)
    check_prompt(request.prompt)
    body = json.dumps(request.model_dump(mode="json"), sort_keys=True)
    fingerprint = "text:" + hashlib.sha256(body.encode()).hexdigest()
    store = IdempotencyStore(svc.redis, svc.settings.idempotency_ttl)
    with store.claim(idempotency_key, fingerprint) as existing:
        if existing is not None:
            return _existing(svc, existing), False
        text = TextRequestInfo(prompt=request.prompt, seed=request.seed, size=request.size)
        job = svc.jobs.new(kind="text", queue=queue, options=request.options, text=text)
        _enqueue(svc, job)
        store.remember(idempotency_key, fingerprint, job.id)
        return job, True


def _existing(svc: Services, job_id: str) -> Job:
    job = svc.jobs.get(job_id)
    if job is None:  # the record was deleted while the key was still remembered
        raise ApiError(409, "idempotency_key_stale", "the job this Idempotency-Key created no longer exists; "
                       "use a new key")
    return job


def _enqueue(svc: Services, job: Job) -> None:
    svc.jobs.create(job)
    try:
        svc.celery.send_task(RUN_JOB, args=[job.id], queue=job.queue)
    except Exception as exc:  # broker down between the record and the message
        log.warning("queueing job %s failed: %s", job.id, exc)
        svc.jobs.transition(job.id, "failed", error=JobError(
            code="unavailable", retryable=True, message="the job could not be queued (broker unreachable); retry"))
        raise ApiError(503, "unavailable", "the job queue (Redis) is not reachable; try again shortly",
                       {"Retry-After": "5"}) from None
