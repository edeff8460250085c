"""Publishing a run's progress: every pipeline ProgressEvent goes to the job's stream
and updates the job record (current stage, overall progress, per-stage status)."""

from __future__ import annotations

from collections.abc import Sequence

from pipeline.progress import ProgressEvent
from service.jobs import JobStore
from service.schemas import StageState

_STAGE_STATUS = {
    "started": "running",
    "progress": "running",
    "finished": "finished",
    "failed": "failed",
    "skipped": "skipped",
}


class ProgressReporter:
    """The `progress` callback of `Pipeline.run` for one job."""

    def __init__(self, jobs: JobStore, job_id: str, stages: Sequence[StageState] = (), progress: float = 0.0):
        self.jobs = jobs
        self.job_id = job_id
        self.stages: dict[str, StageState] = {s.name: s for s in stages}
        self.progress = progress
        self._started_at: dict[str, float] = {}

    def __call__(self, e: ProgressEvent) -> None:
        self.jobs.append_event(self.job_id, "progress", e.to_dict())
        if e.status == "started":
            self._started_at[e.stage] = e.elapsed
        seconds = None
        if e.status == "finished" and e.stage in self._started_at:
            seconds = round(e.elapsed - self._started_at[e.stage], 3)
            self.jobs.record_stage_seconds(e.stage, seconds)
        previous = self.stages.get(e.stage)
        self.stages[e.stage] = StageState(
            name=e.stage,
            status=_STAGE_STATUS[e.status],
            seconds=seconds if seconds is not None else (previous.seconds if previous else None),
            message=e.message if e.status != "progress" or previous is None else previous.message,
        )
        # Overall progress never decreases, also across a retried attempt.
        self.progress = max(self.progress, e.fraction)
        self.jobs.update(
            self.job_id,
            stage=e.stage,
            progress=self.progress,
            stages=[s.model_dump(mode="json") for s in self.stages.values()],
        )
