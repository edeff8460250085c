"""A job's pipeline config: the client's options, with every path the server's own.

Options select backends and numbers. Settings that name files or folders
(`pipeline.config.SERVER_PATH`: the asset library, the template cache) would let a
client make the worker read or write anywhere it can, so options may not set them:
the API refuses such a job with 422, and the worker checks again, since a record is
its input whatever wrote it. The server sets them through its own settings
(PANO3D_ASSET_LIBRARY here; the template cache follows PANO3D_CACHE).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pipeline.config import PipelineConfig, config_from_dict, server_path_keys
from pipeline.errors import Pano3DError


def job_config(options: dict[str, Any] | None, asset_library: Path | None = None) -> PipelineConfig:
    """The config of a job's `options`; Pano3DError when they set a server path or are invalid.

    asset_library: the server's asset folder (None: the shipped library).
    """
    refused = server_path_keys(options)
    if refused:
        raise Pano3DError(
            f"options: {', '.join(refused)} name(s) a folder on the server and can only be set by the "
            "server's configuration (PANO3D_ASSET_LIBRARY, PANO3D_CACHE, PANO3D_MODELS_DIR: docs/service.md); "
            "remove them from the job's options"
        )
    config = config_from_dict(options)
    if asset_library is not None:
        config.generate.library = str(asset_library)
    return config
