"""The per-key storage quota (`PANO3D_QUOTA_BYTES`): what a key's jobs hold in storage,
their inputs and outputs as their records list them, may not pass the quota when a
new job is submitted.

The sum is taken from the job records (sizes are recorded when files are stored), so
no counter can drift from the files; a key has at most a retention period of jobs, and
one HMGET per job in one round trip is cheap next to an upload. Outputs of jobs still
running are not known yet, so a key can pass its quota by those; its next submission
is refused then.
"""

from __future__ import annotations

import json

from api.errors import ApiError
from api.services import Services
from service.jobs import owner_index, record_key, text

GIB = 1024**3


def stored_bytes(svc: Services, owner: str) -> int:
    """Bytes of inputs and outputs the owner's jobs list (canceled ones hold none)."""
    ids = svc.redis.zrange(owner_index(owner), 0, -1)
    with svc.redis.pipeline(transaction=False) as p:
        for raw in ids:
            # without withscores the reply is members only; redis-py's type adds (member, score) pairs
            p.hmget(record_key(text(raw)), "status", "inputs", "outputs")  # type: ignore[arg-type]
        rows = p.execute()
    total = 0
    for status, *lists in rows:
        if status is None or json.loads(status) == "canceled":  # a canceled job's files are deleted
            continue
        total += sum(f["size"] for value in lists if value for f in json.loads(value))
    return total


def check_quota(svc: Services, owner: str, incoming: int) -> None:
    """413 `quota_exceeded` when storing `incoming` more bytes would pass the quota."""
    quota = svc.settings.quota_bytes
    if not quota:
        return
    used = stored_bytes(svc, owner)
    if used + incoming > quota:
        raise ApiError(
            413,
            "quota_exceeded",
            f"this API key's jobs hold {used / GIB:.2f} GiB of its {quota / GIB:.2f} GiB storage quota "
            f"and this upload needs {incoming / GIB:.3f} GiB more; delete finished jobs you no longer "
            "need (DELETE /v1/jobs/{id}) or wait until they expire (PANO3D_RETENTION)",
        )
