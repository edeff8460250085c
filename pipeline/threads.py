"""Compute threads of a process that runs the pipeline (one by default), and the processes
`pano3d compose` forks for its per-object stages.

Measured on the 8-object room of docs/benchmarks.md (2-core machine): torch's default
(one thread per core) gains little on an idle machine and, on a shared one, spin-waits
against the other processes (load 7-9: 130-152 s wall, 51-59 s CPU, against 39-48 s and
18-20 s with one thread). Parallelism comes from processes instead: the service's
`--workers`, the bench's `--jobs`, and in `pano3d compose` the align and refine stages'
objects and the export's novel view spread over `default_processes()` forked processes
(`pipeline.forking`). Results do not depend on the count (the stages' torch
and OpenCV work is deterministic for any thread count), so it is a process setting, not
part of the pipeline config or of any checkpoint fingerprint; nor do they depend on the
process count (each object's fit is seeded by itself).
"""

from __future__ import annotations

import os

#: Threads per process unless told otherwise (`pano3d compose --threads`,
#: `pano3d bench --threads`, the worker's PANO3D_WORKER_THREADS).
DEFAULT_THREADS = 1
#: Most threads a process may ask for (more than any machine this runs on has cores).
MAX_THREADS = 256
#: Most processes `pano3d compose` forks by default: the 2-core machine of docs/benchmarks.md
#: (8 objects, about 4 s of align and 1 s of refine); more cores than objects gain nothing.
DEFAULT_MAX_PROCESSES = 2


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity, which a container's limit sets)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def default_processes(threads: int = DEFAULT_THREADS) -> int:
    """Processes for the per-object stages of one `pano3d compose` with `threads` threads
    each: as many as fill the usable cores, at most DEFAULT_MAX_PROCESSES; 1 (no fork) on
    one core. The service's worker and the bench keep 1: their parallelism is their own
    processes (the worker's are daemons, which may not fork a pool)."""
    return max(1, min(DEFAULT_MAX_PROCESSES, usable_cores() // threads))


def set_threads(threads: int = DEFAULT_THREADS) -> None:
    """Use `threads` compute threads in torch's and OpenCV's pools of this process."""
    if not 1 <= threads <= MAX_THREADS:
        raise ValueError(f"threads must be 1 .. {MAX_THREADS}, got {threads}")
    import cv2
    import torch

    torch.set_num_threads(threads)
    cv2.setNumThreads(threads)
