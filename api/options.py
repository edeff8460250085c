"""A job's `options`: pipeline config overrides, checked before anything is stored."""

from __future__ import annotations

from typing import Any

from api.errors import ApiError
from pipeline.config import PipelineConfig
from pipeline.errors import Pano3DError
from worker.jobconfig import job_config
from worker.queue import queue_for


def checked_config(options: dict[str, Any]) -> tuple[PipelineConfig, str]:
    """The pipeline config of `options` and the queue it needs, or a 422 naming the bad key
    (a path setting, which only the server's configuration may set, among them)."""
    try:
        config = job_config(options)
        return config, queue_for(config)
    except Pano3DError as exc:
        raise ApiError(422, "invalid_options", str(exc)) from None
