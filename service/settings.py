"""Service settings shared by the API, the worker and `pano3d serve`.

Read from PANO3D_* environment variables so that the API process and the Celery worker
process (started separately, by `pano3d serve` or by a deployment) agree on the broker,
the storage and the limits without a config file.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from pipeline.errors import Pano3DError
from pipeline.threads import DEFAULT_THREADS, MAX_THREADS
from service.env import DEFAULT_DATA_DIR, ENV_PREFIX

MIB = 1024 * 1024


class Settings(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    redis_url: str = Field("redis://127.0.0.1:6379/0", description="broker, result backend, job records, events")
    data_dir: Path = Field(Path(DEFAULT_DATA_DIR), description="local storage, worker work areas, embedded Redis")
    storage: Literal["local", "s3"] = Field("local", description="storage backend: local files or an S3 bucket")
    job_time_limit: int = Field(3600, ge=10, description="seconds a job may run before it fails with 'timeout'")
    max_attempts: int = Field(3, ge=1, description="deliveries of one job (worker lost) before it is failed")
    worker_max_tasks_per_child: int = Field(50, ge=1, description="recycle a worker process after this many jobs")
    worker_threads: int = Field(
        DEFAULT_THREADS,
        ge=1,
        le=MAX_THREADS,
        description="torch and OpenCV threads of each worker process (one job each); more jobs at once come "
        "from more worker processes (docs/service.md, 'Concurrency')",
    )
    warm_backends: list[str] = Field(
        [],
        description="learned backends (stage.name, comma-separated: segment.grounded-sam,depth.depth-anything) "
        "and backend options (background.layout=horizon) "
        "whose models each worker process loads after the fork, on device auto, and keeps for its jobs; "
        "empty (the default, a CPU worker): none",
    )
    event_stream_maxlen: int = Field(10_000, ge=100, description="events kept per job stream (approximate)")
    event_retention: int = Field(7 * 24 * 3600, ge=60, description="seconds a finished job's event stream is kept")
    idempotency_ttl: int = Field(24 * 3600, ge=60, description="seconds an Idempotency-Key is remembered")
    sse_keepalive: float = Field(15.0, gt=0, le=120, description="seconds between SSE keep-alive comments")
    sse_max_streams: int = Field(
        500,
        ge=1,
        description="open event streams per API process; each holds one "
        "connection of a Redis pool of their own (more: 503 busy)",
    )
    sse_max_streams_per_key: int = Field(
        20, ge=0, description="open event streams per API key and API process (more: 429; 0: no limit)"
    )
    redis_max_connections: int = Field(
        100,
        ge=1,
        description="Redis connections of each API process's pool for "
        "requests; a request waits for one up to "
        "redis_pool_timeout",
    )
    redis_pool_timeout: float = Field(
        5.0, gt=0, description="seconds a request waits for a free Redis connection before it is answered 503 busy"
    )
    heartbeat_interval: float = Field(10.0, gt=0, description="seconds between worker heartbeats")
    lease_ttl: float = Field(
        30.0,
        ge=1,
        description="seconds a running job's lease lasts without a refresh; "
        "a job whose lease lapsed has lost its worker and is requeued",
    )
    asset_library: Path | None = Field(
        None,
        description="asset folder with catalogue.json the worker's library "
        "generators use (unset: the shipped library); jobs cannot "
        "choose a folder",
    )
    retention: int = Field(
        7 * 24 * 3600,
        ge=0,
        description="seconds a finished job (its files and record) is kept after it ended; 0: until deleted",
    )
    quota_bytes: int = Field(
        10 * 1024 * MIB, ge=0, description="stored bytes (inputs + outputs) one API key's jobs may hold; 0: no quota"
    )
    web_modules: Path | None = Field(
        None,
        description="node_modules of tools/web (the page's JavaScript, the API docs); unset: the source checkout's",
    )
    # Access and limits (API).
    keys_file: Path | None = Field(
        None, description="API keys file (`pano3d keys create`); unset: no keys, localhost only"
    )
    max_body_bytes: int = Field(100 * MIB, ge=1024, description="largest request body, counted while it streams")
    max_image_pixels: int = Field(16384 * 8192, ge=1, description="largest image (width x height) accepted")
    max_zip_bytes: int = Field(1024 * MIB, ge=1, description="largest total uncompressed size of a scene zip")
    max_zip_files: int = Field(2000, ge=1, description="most members of a scene zip")
    max_zip_ratio: float = Field(
        200.0,
        ge=1,
        description="largest uncompressed / compressed size of a scene zip member, counted while it is decompressed",
    )
    disk_reserve_bytes: int = Field(
        256 * MIB,
        ge=0,
        description="free space the data folder keeps: uploads and job "
        "stages that would go below it are refused "
        "(507 insufficient_storage)",
    )
    rate_limit: float = Field(20.0, ge=0, description="requests per second per API key, sustained (0: no limit)")
    rate_burst: int = Field(200, ge=1, description="requests per API key allowed at once above the sustained rate")
    max_active_jobs: int = Field(8, ge=0, description="queued + running jobs per API key (0: no limit)")
    cors_origins: list[str] = Field(default_factory=list, description="origins allowed by CORS (none: CORS off)")
    # S3 storage (storage = s3); credentials come from boto3's usual chain (AWS_ACCESS_KEY_ID, ...).
    s3_bucket: str | None = Field(None, description="bucket for job files")
    s3_endpoint_url: str | None = Field(None, description="S3 API endpoint the service uses (unset: AWS)")
    s3_public_endpoint_url: str | None = Field(
        None,
        description="endpoint presigned download URLs are signed for, as clients reach it (unset: s3_endpoint_url)",
    )
    s3_region: str = Field("us-east-1", description="region the requests are signed for")
    s3_addressing_style: Literal["path", "virtual", "auto"] = Field(
        "path", description="path style suits S3-compatible stores and local endpoints"
    )
    s3_checksums: Literal["when_required", "when_supported"] = Field(
        "when_required", description="when boto3 adds CRC checksums; many S3-compatible stores reject them"
    )
    s3_presign_seconds: int = Field(600, ge=1, le=7 * 24 * 3600, description="lifetime of a download URL")
    s3_multipart_bytes: int = Field(8 * MIB, ge=5 * MIB, description="files from this size upload in parts of it")
    s3_create_bucket: bool = Field(False, description="create the bucket at API start when it is missing")

    @field_validator("cors_origins", "warm_backends", mode="before")
    @classmethod
    def _comma_separated(cls, value: object) -> object:
        # The environment holds one string: "https://a.example,https://b.example".
        if isinstance(value, str):
            return [v.strip() for v in value.split(",") if v.strip()]
        return value

    @model_validator(mode="after")
    def _limits_fit(self) -> Settings:
        # Celery's Redis transport redelivers an unacked job after visibility_timeout;
        # it must outlast the hard limit or a long job would run twice.
        if self.visibility_timeout <= self.hard_time_limit:
            raise ValueError("visibility timeout must exceed the hard time limit")
        if self.storage == "s3" and not self.s3_bucket:
            raise ValueError("storage s3 needs PANO3D_S3_BUCKET")
        return self

    # The worker stops a job cooperatively at job_time_limit (between stages and
    # objects); Celery's soft limit is the backstop for a stage that never returns,
    # the hard limit kills the process after that.
    @property
    def soft_time_limit(self) -> int:
        return self.job_time_limit + 60

    @property
    def hard_time_limit(self) -> int:
        return self.soft_time_limit + 60

    @property
    def visibility_timeout(self) -> int:
        return self.hard_time_limit + 3600

    @property
    def storage_dir(self) -> Path:
        return self.data_dir / "storage"

    @property
    def work_dir(self) -> Path:
        return self.data_dir / "work"

    def to_env(self) -> dict[str, str]:
        """The environment that makes `Settings.from_env()` in a child process equal self."""
        env = {}
        for name, value in self.model_dump().items():
            if value is not None:  # unset stays unset (there is no "None" in the environment)
                env[ENV_PREFIX + name.upper()] = ",".join(value) if isinstance(value, list) else str(value)
        return env

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None, **overrides: object) -> Settings:
        env = os.environ if environ is None else environ
        values: dict[str, object] = {
            name: env[ENV_PREFIX + name.upper()] for name in cls.model_fields if ENV_PREFIX + name.upper() in env
        }
        values.update({k: v for k, v in overrides.items() if v is not None})
        try:
            return cls.model_validate(values)
        except ValidationError as exc:
            where = "; ".join(f"{_env_name(e['loc'])}: {e['msg']}" for e in exc.errors())
            raise Pano3DError(f"invalid service settings: {where}") from None


def _env_name(loc: tuple[int | str, ...]) -> str:
    return ENV_PREFIX + str(loc[0]).upper() if loc else "settings"
