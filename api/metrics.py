"""Prometheus text exposition, written by hand from Redis.

The numbers come from Redis rather than process memory because the worker processes
that run the stages are not the process that is scraped.
"""

from __future__ import annotations

from typing import get_args

import redis

from service.jobs import STAGE_COUNT, STAGE_SECONDS, STATUS_COUNTS, text
from service.schemas import JobStatus
from worker.queue import CPU_QUEUE, GPU_QUEUE

#: kombu's Redis transport keeps one list per queue and priority step; `<queue>` holds
#: messages without a priority, `<queue>\x06\x16<n>` the others.
_PRIORITY_SUFFIXES = ("", "\x06\x163", "\x06\x166", "\x06\x169")


def _label(value: str) -> str:
    return value.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")


def render_metrics(client: redis.Redis, workers: int) -> str:
    statuses = {text(k): int(v) for k, v in client.hgetall(STATUS_COUNTS).items()}
    seconds = {text(k): float(v) for k, v in client.hgetall(STAGE_SECONDS).items()}
    counts = {text(k): int(v) for k, v in client.hgetall(STAGE_COUNT).items()}
    with client.pipeline(transaction=False) as p:
        for queue in (CPU_QUEUE, GPU_QUEUE):
            for suffix in _PRIORITY_SUFFIXES:
                p.llen(queue + suffix)
        lengths = p.execute()
    n = len(_PRIORITY_SUFFIXES)
    depth = {CPU_QUEUE: sum(lengths[:n]), GPU_QUEUE: sum(lengths[n:])}
    lines = ["# HELP pano3d_jobs Jobs by status.", "# TYPE pano3d_jobs gauge"]
    lines += [f'pano3d_jobs{{status="{s}"}} {statuses.get(s, 0)}' for s in get_args(JobStatus)]
    lines += [
        "# HELP pano3d_queue_depth Jobs waiting in a Celery queue (not yet taken by a worker).",
        "# TYPE pano3d_queue_depth gauge",
    ]
    lines += [f'pano3d_queue_depth{{queue="{q}"}} {d}' for q, d in depth.items()]
    lines += [
        "# HELP pano3d_workers Workers with a live heartbeat.",
        "# TYPE pano3d_workers gauge",
        f"pano3d_workers {workers}",
    ]
    lines += [
        "# HELP pano3d_stage_seconds Wall time of pipeline stages that ran (restored ones excluded).",
        "# TYPE pano3d_stage_seconds summary",
    ]
    for stage in sorted(counts):
        lines.append(f'pano3d_stage_seconds_sum{{stage="{_label(stage)}"}} {seconds.get(stage, 0.0):.6f}')
        lines.append(f'pano3d_stage_seconds_count{{stage="{_label(stage)}"}} {counts[stage]}')
    return "\n".join(lines) + "\n"
