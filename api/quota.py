"""The per-key storage quota (`PANO3D_QUOTA_BYTES`): what a key's jobs hold in storage,
their inputs and outputs as their records list them, may not pass the quota when a
new job is submitted.

What a key holds is a counter (`service.jobs.JobStore.stored_bytes`, one GET) that
moves in the same transaction as every record change that stores or deletes files;
the sweeper sets it again from the records every round, so it cannot drift for long.
Outputs of jobs still running are not known yet, so a key can pass its quota by
those; its next submission is refused then.
"""

from __future__ import annotations

from api.errors import ApiError
from api.services import Services

GIB = 1024**3


def check_quota(svc: Services, owner: str, incoming: int) -> None:
    """413 `quota_exceeded` when storing `incoming` more bytes would pass the quota."""
    quota = svc.settings.quota_bytes
    if not quota:
        return
    used = svc.jobs.stored_bytes(owner)
    if used + incoming > quota:
        raise ApiError(
            413,
            "quota_exceeded",
            f"this API key's jobs hold {used / GIB:.2f} GiB of its {quota / GIB:.2f} GiB storage quota "
            f"and this upload needs {incoming / GIB:.3f} GiB more; delete finished jobs you no longer "
            "need (DELETE /v1/jobs/{id}) or wait until they expire (PANO3D_RETENTION)",
        )
