"""Service settings shared by the API, the worker and `pano3d serve`.

Read from PANO3D_* environment variables so that the API process and the Celery worker
process (started separately, by `pano3d serve` or by a deployment) agree on the broker,
the storage and the limits without a config file.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from pipeline.errors import Pano3DError

#: Default data directory (relative to the working directory), ignored by git.
DEFAULT_DATA_DIR = ".pano3d-data"


class Settings(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    redis_url: str = Field("redis://127.0.0.1:6379/0", description="broker, result backend, job records, events")
    data_dir: Path = Field(Path(DEFAULT_DATA_DIR), description="local storage, worker work areas, embedded Redis")
    storage: Literal["local"] = Field("local", description="storage backend (S3 arrives with the hardening issue)")
    job_time_limit: int = Field(3600, ge=10, description="seconds a job may run before it fails with 'timeout'")
    max_attempts: int = Field(3, ge=1, description="deliveries of one job (worker lost) before it is failed")
    worker_max_tasks_per_child: int = Field(50, ge=1, description="recycle a worker process after this many jobs")
    event_stream_maxlen: int = Field(10_000, ge=100, description="events kept per job stream (approximate)")
    event_retention: int = Field(7 * 24 * 3600, ge=60, description="seconds a finished job's event stream is kept")
    idempotency_ttl: int = Field(24 * 3600, ge=60, description="seconds an Idempotency-Key is remembered")
    sse_keepalive: float = Field(15.0, gt=0, le=120, description="seconds between SSE keep-alive comments")
    heartbeat_interval: float = Field(10.0, gt=0, description="seconds between worker heartbeats")

    @model_validator(mode="after")
    def _limits_fit(self) -> "Settings":
        # Celery's Redis transport redelivers an unacked job after visibility_timeout;
        # it must outlast the hard limit or a long job would run twice.
        if self.visibility_timeout <= self.hard_time_limit:
            raise ValueError("visibility timeout must exceed the hard time limit")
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
        return {ENV_PREFIX + name.upper(): str(value) for name, value in self.model_dump().items()}

    @classmethod
    def from_env(cls, environ: dict[str, str] | None = None, **overrides) -> "Settings":
        env = os.environ if environ is None else environ
        values = {name: env[ENV_PREFIX + name.upper()] for name in cls.model_fields if ENV_PREFIX + name.upper() in env}
        values.update({k: v for k, v in overrides.items() if v is not None})
        try:
            return cls.model_validate(values)
        except ValidationError as exc:
            where = "; ".join(f"{_env_name(e['loc'])}: {e['msg']}" for e in exc.errors())
            raise Pano3DError(f"invalid service settings: {where}") from None


ENV_PREFIX = "PANO3D_"


def _env_name(loc: tuple) -> str:
    return ENV_PREFIX + str(loc[0]).upper() if loc else "settings"
