"""The per-key storage quota (`PANO3D_QUOTA_BYTES`): what a key's jobs hold in storage,
their inputs and outputs as their records list them, may not pass the quota when a
new job is submitted.

What a key holds is a counter (`pano3d:owner:<key>:stored`) that moves in the same
transaction as every record change that stores or deletes files; the sweeper sets it
again from the records every round, so it cannot drift for long. The submission reads
it in the script that also takes the job's active-job slot (`JobStore.admit`), one
round trip. Outputs of jobs still running are not known yet, so a key can pass its
quota by those; its next submission is refused then.
"""

from __future__ import annotations

from api.errors import ApiError

GIB = 1024**3


def quota_exceeded(used: int, quota: int, incoming: int) -> ApiError:
    """413 `quota_exceeded`: the key's jobs hold `used` bytes and `incoming` more would pass `quota`."""
    return ApiError(
        413,
        "quota_exceeded",
        f"this API key's jobs hold {used / GIB:.2f} GiB of its {quota / GIB:.2f} GiB storage quota "
        f"and this upload needs {incoming / GIB:.3f} GiB more; delete finished jobs you no longer "
        "need (DELETE /v1/jobs/{id}) or wait until they expire (PANO3D_RETENTION)",
    )
