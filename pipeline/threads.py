"""Compute threads of a process that runs the pipeline: one by default.

Measured on the 8-object room of docs/benchmarks.md (2-core machine): torch's default
(one thread per core) gains little on an idle machine and, on a shared one, spin-waits
against the other processes (load 7-9: 130-152 s wall, 51-59 s CPU, against 39-48 s and
18-20 s with one thread). Parallelism comes from processes instead: the service's
`--workers`, the bench's `--jobs`. Results do not depend on the count (the stages' torch
and OpenCV work is deterministic for any thread count), so it is a process setting, not
part of the pipeline config or of any checkpoint fingerprint.
"""

from __future__ import annotations

#: Threads per process unless told otherwise (`pano3d compose --threads`,
#: `pano3d bench --threads`, the worker's PANO3D_WORKER_THREADS).
DEFAULT_THREADS = 1
#: Most threads a process may ask for (more than any machine this runs on has cores).
MAX_THREADS = 256


def set_threads(threads: int = DEFAULT_THREADS) -> None:
    """Use `threads` compute threads in torch's and OpenCV's pools of this process."""
    if not 1 <= threads <= MAX_THREADS:
        raise ValueError(f"threads must be 1 .. {MAX_THREADS}, got {threads}")
    import cv2
    import torch

    torch.set_num_threads(threads)
    cv2.setNumThreads(threads)
