"""Work in forked processes: they start with this process's memory (the state, meshes,
loaded modules), so nothing is pickled to them, and each sends its result back pickled.

Used by `pano3d compose` for the second core (`pipeline.threads.default_processes`):
the align and refine stages' objects (`pipeline.stages.base.run_per_object`) and the
export's novel-view preview. Only on the CPU (a CUDA context does not survive a fork)
and where the OS can fork; callers run the work in this process otherwise.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from typing import Any


def can_fork(device_type: str = "cpu") -> bool:
    """Whether work on a device of this type may go to forked processes here."""
    return device_type == "cpu" and "fork" in multiprocessing.get_all_start_methods()


#: The function of the pool being started: set just before its processes fork, which all
#: happens in Forked's constructor (a fork pool starts every process at its first submit).
_FN: Callable[[int], Any] | None = None


def _call(index: int) -> Any:
    assert _FN is not None, "run only in Forked's processes"
    return _FN(index)


class Forked:
    """fn(0), ..., fn(n - 1) in up to `processes` forked processes, all started at once;
    `results()` yields their values in order (raising what fn raised). Use as a context
    manager: leaving it waits for the calls in flight and drops those not yet started."""

    def __init__(self, fn: Callable[[int], Any], n: int, processes: int):
        global _FN
        _FN = fn
        self._pool = ProcessPoolExecutor(max(1, min(processes, n)), mp_context=multiprocessing.get_context("fork"))
        try:
            self._futures: list[Future[Any]] = [self._pool.submit(_call, k) for k in range(n)]
        finally:
            _FN = None

    def results(self) -> Iterator[Any]:
        for future in self._futures:
            yield future.result()

    def __enter__(self) -> Forked:
        return self

    def __exit__(self, *exc: object) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)
