"""A job's `options`: pipeline config overrides, checked before anything is stored."""

from __future__ import annotations

import json
from functools import lru_cache
from typing import Any

from api.errors import ApiError
from pipeline.config import PipelineConfig
from pipeline.errors import Pano3DError
from worker.jobconfig import job_config
from worker.queue import queue_for

#: Distinct option sets whose config is kept: clients mostly send the same few (none at all,
#: or a preset), and building a PipelineConfig was a tenth of a text submission's CPU.
CACHED_OPTION_SETS = 256


def checked_config(options: dict[str, Any]) -> tuple[PipelineConfig, str]:
    """The pipeline config of `options` and the queue it needs, or a 422 naming the bad key
    (a path setting, which only the server's configuration may set, among them).

    The config is shared between the submissions that sent the same options: read it,
    do not change it. The queue is looked up each time: it reads the backend registry."""
    try:
        key = json.dumps(options, sort_keys=True, allow_nan=False)
    except ValueError:  # NaN or infinity (never equal to itself): not a cache key
        key = None
    try:
        config = job_config(options) if key is None else _config(key)
        return config, queue_for(config)
    except Pano3DError as exc:
        raise ApiError(422, "invalid_options", str(exc)) from None


@lru_cache(maxsize=CACHED_OPTION_SETS)
def _config(options_json: str) -> PipelineConfig:
    """job_config of the options, by their canonical JSON (a pure function of it)."""
    return job_config(json.loads(options_json))
