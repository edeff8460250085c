"""Progress events of a pipeline run.

The runner emits one `ProgressEvent` per stage start, per unit of work inside a stage
(objects, mostly) and per stage end. `fraction` is the run's overall completion in
[0, 1] and never decreases; the CLI draws it as a bar, the worker publishes it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Literal

Status = Literal["started", "progress", "finished", "failed", "skipped"]


@dataclass(frozen=True)
class ProgressEvent:
    stage: str
    status: Status
    fraction: float
    message: str = ""
    index: int | None = None  # object (or other unit) index, 0-based
    total: int | None = None
    elapsed: float = 0.0  # seconds since the run started

    def to_dict(self) -> dict:
        return asdict(self)


ProgressCallback = Callable[[ProgressEvent], None]


class ProgressTracker:
    """Turns stage-local progress into monotonic overall fractions.

    weights: relative cost of each stage (any positive numbers, normalised here).
    """

    def __init__(self, weights: dict[str, float], callback: ProgressCallback | None):
        total = sum(weights.values())
        self._start = {}
        acc = 0.0
        for stage, w in weights.items():
            self._start[stage] = acc / total
            acc += w
        self._span = {s: w / total for s, w in weights.items()}
        self._callback = callback
        self._t0 = time.perf_counter()
        self._last = 0.0

    def emit(
        self,
        stage: str,
        status: Status,
        local: float,
        message: str = "",
        index: int | None = None,
        total: int | None = None,
    ) -> None:
        f = self._start[stage] + self._span[stage] * min(max(local, 0.0), 1.0)
        self._last = max(self._last, min(f, 1.0))
        if status == "finished" and stage == list(self._start)[-1]:
            self._last = 1.0
        if self._callback is not None:
            self._callback(
                ProgressEvent(
                    stage, status, round(self._last, 6), message, index, total, round(time.perf_counter() - self._t0, 3)
                )
            )
