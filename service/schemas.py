"""The job object: what `GET /v1/jobs/{id}` returns and the terminal event carries.

The worker writes it (field by field, into the job's Redis hash) and the API reads it,
so the model lives here, below both.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

JobStatus = Literal["queued", "running", "succeeded", "failed", "canceled"]
TERMINAL: frozenset[str] = frozenset({"succeeded", "failed", "canceled"})
JobKind = Literal["panorama", "text"]
#: The owner of every job while the service runs without API keys.
ANONYMOUS = "anonymous"


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class JobError(_Model):
    code: str = Field(description="machine-readable: invalid_input, stage_failed, timeout, worker_lost, internal")
    message: str = Field(description="what went wrong and what to do about it")
    retryable: bool = Field(False, description="whether submitting the same job again may succeed")


class StageState(_Model):
    name: str
    status: Literal["running", "finished", "failed", "skipped"]
    seconds: float | None = Field(None, description="wall time of the stage (restored ones: of the run that made it)")
    message: str = ""


class ObjectState(_Model):
    name: str = Field(description="instance name (mask file stem)")
    label: str
    status: str = Field(description="placed or failed")
    error: str | None = None
    source: str | None = Field(None, description="where its shape came from, e.g. library:<asset id>")
    seconds: dict[str, float] = Field(default_factory=dict, description="wall time per stage")
    support: str | None = Field(None, description="what it stands on: floor, wall or another object's name")
    warnings: list[str] = Field(
        default_factory=list,
        description="what makes its placement doubtful (floating, outside the room, size outside its range...)",
    )


class OutputFile(_Model):
    name: str = Field(description="file name relative to the scene, e.g. scene.glb or objects/bed_0.glb")
    size: int
    sha256: str
    content_type: str
    url: str = Field(description="download path, relative to the server (GET /v1/jobs/{id}/files/{name})")


class InputFile(_Model):
    slot: str = Field(description="form field: panorama, masks, label_map, labels, coco, boxes, depth, poses, scene")
    filename: str | None = Field(None, description="the uploaded file's name (masks: the instance name)")
    stored_as: str = Field(description="its name in the job's input area (chosen by the server)")
    size: int


class Frame(_Model):
    """Coordinate frames and units of the outputs (docs/conventions.md)."""

    units: str = "metres"
    world: str = "right-handed, Z up, panorama centre at the origin, +Y at the panorama's middle column"
    glb_axes: str = "glTF: +Y up; world (x, y, z) -> glTF (x, z, -y)"
    ply_axes: str = Field("y-up", description="axes of the PLY files (export.ply_axes): y-up, z-up or y-down")


class TextRequestInfo(_Model):
    prompt: str
    seed: int
    size: int
    parsed: dict[str, Any] | None = Field(
        None, description="room_type, objects, labels, unknown_words, not_placed (set once the layout is made)"
    )


class JobUrls(_Model):
    self: str
    events: str
    files: str


class Job(_Model):
    id: str
    kind: JobKind
    status: JobStatus
    queue: str = Field(description="Celery queue: cpu or gpu")
    stage: str | None = Field(None, description="the stage running now (or the last one)")
    progress: float = Field(0.0, ge=0, le=1, description="overall completion, never decreases")
    stages: list[StageState] = Field(default_factory=list, description="in the order they ran")
    objects: list[ObjectState] = Field(default_factory=list)
    error: JobError | None = None
    outputs: list[OutputFile] = Field(default_factory=list)
    frame: Frame | None = None
    inputs: list[InputFile] = Field(default_factory=list)
    options: dict[str, Any] = Field(default_factory=dict, description="pipeline config overrides as submitted")
    text: TextRequestInfo | None = None
    warnings: list[str] = Field(
        default_factory=list,
        description="what input validation changed or skipped; once "
        "done also the stages' fallbacks and the summary of doubtful objects",
    )
    attempts: int = Field(0, description="times a worker started this job")
    owner: str = Field(
        ANONYMOUS,
        description="id of the API key that submitted the job (its files and events are visible to that key only)",
    )
    created_at: str
    started_at: str | None = None
    finished_at: str | None = None
    updated_at: str
    urls: JobUrls


def job_urls(job_id: str) -> JobUrls:
    base = f"/v1/jobs/{job_id}"
    return JobUrls(self=base, events=f"{base}/events", files=f"{base}/files/")
