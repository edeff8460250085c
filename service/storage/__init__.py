"""Object storage for job inputs and outputs: one interface (`base.Storage`), a
local-filesystem backend (`local`) and an S3 backend (`s3`), chosen by `make_storage`.

Keys look like `jobs/<job id>/inputs/panorama.png` or `jobs/<job id>/outputs/scene.glb`.
They are built only by `job_key`, from server-chosen input names and the pipeline's
output names (instance names there are restricted to [A-Za-z0-9_.-]), never from a
path in a request; `check_key` rejects anything that could leave the storage root.
The backends import `base` only, so none of them imports this package back.
"""

from __future__ import annotations

from service.settings import Settings
from service.storage.base import (
    CHUNK,
    InsufficientStorage,
    NotFound,
    ObjectInfo,
    Storage,
    StorageError,
    check_free_space,
    check_key,
    free_bytes,
    is_disk_full,
    job_key,
    job_prefix,
    sha256_file,
)
from service.storage.local import LocalStorage

__all__ = [
    "CHUNK",
    "InsufficientStorage",
    "LocalStorage",
    "NotFound",
    "ObjectInfo",
    "Storage",
    "StorageError",
    "check_free_space",
    "check_key",
    "free_bytes",
    "is_disk_full",
    "job_key",
    "job_prefix",
    "make_storage",
    "sha256_file",
]


def make_storage(settings: Settings) -> Storage:
    """The backend the settings name."""
    if settings.storage == "s3":
        from service.storage.s3 import S3Storage  # boto3 loads only where S3 is used

        return S3Storage.from_settings(settings)
    return LocalStorage(settings.storage_dir)
