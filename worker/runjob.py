"""Running one job: inputs from storage, `Pipeline.run` with progress and checkpoints in
the job's work area, outputs to storage, the final status in the job record.

Celery may deliver a job more than once (its worker died; acks_late), and the
sweeper requeues a job whose worker vanished. A delivery first takes the job's lease
(worker.lease): a delivery that finds it taken does nothing, so a job never runs twice
at once. A delivery of a finished job does nothing either; a redelivered running job
resumes from the stage checkpoints of the earlier attempt, which stay in
`work/<job id>/` until the job ends. A canceled job's stored files are deleted.
"""

from __future__ import annotations

import logging
import shutil
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from celery.exceptions import SoftTimeLimitExceeded

from pipeline.errors import Pano3DError
from pipeline.progress import ProgressEvent
from service.jobs import now_iso
from service.schemas import TERMINAL, Frame, Job, JobError, ObjectState, TextRequestInfo
from service.storage import InsufficientStorage, check_free_space, is_disk_full, job_prefix
from worker.context import WorkerContext
from worker.lease import Lease, holder_name
from worker.outputs import publish_outputs
from worker.reporter import ProgressReporter
from worker.scenezip import ZipLimits

if TYPE_CHECKING:
    from pipeline.config import PipelineConfig
    from pipeline.multiview.views import MultiViewFolder
    from pipeline.scene import SceneInputs

#: What `execute` returns for a delivery it did not run.
DUPLICATE, LEASE_LOST, MISSING = "duplicate", "lease_lost", "missing"

log = logging.getLogger("pano3d.worker")


def execute(job_id: str, ctx: WorkerContext) -> str:
    """Run the job to a terminal status; returns that status (or DUPLICATE, LEASE_LOST, MISSING)."""
    lease = Lease(ctx.redis, job_id, ctx.settings.lease_ttl, holder_name())
    if not lease.acquire():
        log.info("job %s is held by another worker (its lease is taken); skipping this delivery", job_id)
        return DUPLICATE
    try:
        return _execute(job_id, ctx, lease)
    finally:
        lease.release()


def _execute(job_id: str, ctx: WorkerContext, lease: Lease) -> str:
    job = ctx.jobs.get(job_id)
    if job is None:
        log.warning("job %s has no record; dropping its task", job_id)
        return MISSING
    if job.status in TERMINAL:
        return job.status
    attempt = ctx.jobs.add_attempt(job_id)
    area = ctx.settings.work_dir / job_id
    if attempt > ctx.settings.max_attempts:
        return _finish(
            ctx,
            job_id,
            area,
            "failed",
            error=JobError(
                code="worker_lost",
                retryable=True,
                message=f"the job was started {attempt - 1} times and its worker stopped each time (killed, or out "
                "of memory?); submit it again, with fewer objects or a smaller panorama if it keeps failing",
            ),
        )
    if ctx.jobs.cancel_requested(job_id):
        return _finish(ctx, job_id, area, "canceled")
    if attempt > 1:
        # Said on every way back (a takeover from a gone holder, the sweeper's requeue, or the
        # broker's redelivery after the lease lapsed), which only this start has in common;
        # after the checks above, so a job failed for its attempts or canceled is not said to resume.
        log.warning(
            "job %s: attempt %d; the one before ended without finishing (its worker stopped), "
            "so this one resumes from its checkpoints",
            job_id,
            attempt,
        )
    started = ctx.jobs.transition(
        job_id,
        "running",
        expect={"queued", "running"},
        started_at=job.started_at or now_iso(),
        event={"message": f"attempt {attempt} of at most {ctx.settings.max_attempts}"},
    )
    if started is None:  # canceled through the API while this delivery was starting
        current = ctx.jobs.get(job_id)
        return current.status if current is not None else MISSING
    try:
        return _run(job, ctx, area, lease)
    except Exception as exc:  # the job record must always end terminal, whatever broke
        from worker.inputs import public_names, public_text

        log.exception("job %s failed", job_id)
        error = _error_for(exc, ctx.settings.job_time_limit)
        error.message = public_text(error.message, public_names(job, area / "inputs", ctx.settings.data_dir))
        return _finish(ctx, job_id, area, "failed", error=error)


def _run(job: Job, ctx: WorkerContext, area: Path, lease: Lease) -> str:
    from pipeline.multiview.compose import compose_views
    from pipeline.multiview.views import MultiViewFolder  # noqa: F811 (the check below needs the class at run time)
    from pipeline.runner import Cancelled, Pipeline
    from worker.jobconfig import job_config

    deadline = time.monotonic() + ctx.settings.job_time_limit
    config = job_config(job.options, ctx.settings.asset_library)
    reporter = ProgressReporter(ctx.jobs, job.id, job.stages, job.progress)

    def past_deadline() -> bool:
        return time.monotonic() > deadline

    disk_full: list[InsufficientStorage] = []

    def out_of_space() -> bool:
        try:
            check_free_space(area, 0, ctx.settings.disk_reserve_bytes, "the next stage's files")
        except InsufficientStorage as exc:
            disk_full.append(exc)
        return bool(disk_full)

    # The pipeline polls this between stages and objects: the cooperative time limit,
    # cancellation, a lease that lapsed (another worker may run the job now), and the
    # disk's free-space reserve (a stage that would fill the disk is not started).
    def should_stop() -> bool:
        return past_deadline() or lease.lost.is_set() or ctx.jobs.cancel_requested(job.id) or out_of_space()

    inputs = _prepare(job, ctx, area, config, reporter)
    try:
        if isinstance(inputs, MultiViewFolder):  # several panoramas of one room: one fused scene
            result, _ = compose_views(inputs, config, area / "checkpoints", area / "out", reporter, should_stop)
        else:
            ctx.jobs.update(job.id, warnings=list(inputs.warnings) + [f"{n}: {why}" for n, why in inputs.skipped])
            result = Pipeline(config).run(
                inputs, area / "checkpoints", progress=reporter, out_dir=area / "out", cancel=should_stop
            )
    except Cancelled:
        if lease.lost.is_set():
            # The job and its work area belong to whoever holds the lease now.
            return LEASE_LOST
        if past_deadline():
            return _finish(ctx, job.id, area, "failed", error=_timeout(ctx.settings.job_time_limit))
        if disk_full:
            return _finish(ctx, job.id, area, "failed", error=_error_for(disk_full[0], ctx.settings.job_time_limit))
        return _finish(ctx, job.id, area, "canceled")
    if lease.lost.is_set():
        return LEASE_LOST
    if ctx.jobs.cancel_requested(job.id):  # asked for during the last stage, which the pipeline no longer checks
        return _finish(ctx, job.id, area, "canceled")
    files = dict(result.outputs)
    if job.kind == "text":
        files["panorama.png"] = str(area / "inputs" / "scene" / "panoramas" / "pano.png")
    outputs = publish_outputs(job.id, files, ctx.storage)
    objects = [
        ObjectState(
            name=o.name,
            label=o.label,
            status=o.status,
            error=o.error,
            source=o.asset.source if o.asset else None,
            seconds=o.seconds,
            support=o.support,
            warnings=o.warnings,
        )
        for o in result.objects
    ]
    return _finish(
        ctx,
        job.id,
        area,
        "succeeded",
        outputs=outputs,
        objects=objects,
        progress=1.0,
        frame=Frame(ply_axes=config.export.ply_axes),
        warnings=list(result.warnings),
    )


def _prepare(
    job: Job, ctx: WorkerContext, area: Path, config: PipelineConfig, reporter: ProgressReporter
) -> SceneInputs | MultiViewFolder:
    """The SceneInputs; text jobs first render their panorama (reported as stage `text`)."""
    from worker.inputs import prepare_inputs

    folder = area / "inputs"
    limits = ZipLimits.from_settings(ctx.settings)
    reserve = ctx.settings.disk_reserve_bytes
    if job.kind != "text":
        return prepare_inputs(
            job, ctx.storage, folder, config, on_text=lambda _: None, zip_limits=limits, disk_reserve=reserve
        )
    t0 = time.perf_counter()
    reporter(ProgressEvent("text", "started", 0.0, "procedural room from the prompt"))

    def on_text(text: TextRequestInfo) -> None:
        ctx.jobs.update(job.id, text=text.model_dump(mode="json"))
        parsed = text.parsed
        if parsed is None:  # called once the prompt's layout is known, so never
            raise Pano3DError("the text request reached the worker unparsed")
        placed = len(parsed["labels"]) - len(parsed["not_placed"])
        reporter(
            ProgressEvent(
                "text",
                "finished",
                0.0,
                f"{parsed['room_type']}, {placed} objects",
                elapsed=round(time.perf_counter() - t0, 3),
            )
        )

    return prepare_inputs(job, ctx.storage, folder, config, on_text=on_text, zip_limits=limits, disk_reserve=reserve)


def _finish(ctx: WorkerContext, job_id: str, area: Path, status: str, **fields: Any) -> str:
    active = {"queued", "running"}
    # A cancel asked for at any moment before the job ends wins over its success (in
    # one transaction with the cancel flag: the API's 202 "stopping" always holds).
    if (
        status == "succeeded"
        and ctx.jobs.transition(job_id, status, expect=active, unless_canceled=True, finished_at=now_iso(), **fields)
        is None
    ):
        status, fields = "canceled", {}
    if status == "canceled":  # a canceled job keeps nothing: inputs and any outputs go
        ctx.storage.delete_prefix(job_prefix(job_id))
    if status != "succeeded":
        ctx.jobs.transition(job_id, status, expect=active, finished_at=now_iso(), **fields)
    # Outputs are in storage now; checkpoints only matter while a job can resume.
    shutil.rmtree(area, ignore_errors=True)
    return status


def _error_for(exc: BaseException, limit: int) -> JobError:
    from pipeline.runner import StageFailed

    if isinstance(exc, SoftTimeLimitExceeded) or isinstance(exc.__cause__, SoftTimeLimitExceeded):
        return _timeout(limit)
    if is_disk_full(exc):  # before StageFailed: a stage that hit a full disk says so
        return JobError(
            code="insufficient_storage",
            retryable=False,
            message=str(exc)
            if isinstance(exc, InsufficientStorage)
            else "the server's disk is full (a write failed: no space left); submit the "
            "job again once space has been freed",
        )
    if isinstance(exc, StageFailed):
        return JobError(code="stage_failed", message=str(exc), retryable=False)
    if isinstance(exc, Pano3DError):
        return JobError(code="invalid_input", message=str(exc), retryable=False)
    return JobError(
        code="internal",
        retryable=True,
        message=f"the worker failed unexpectedly ({type(exc).__name__}: {exc}); the worker log has the details",
    )


def _timeout(limit: int) -> JobError:
    return JobError(
        code="timeout",
        retryable=False,
        message=f"the job ran longer than its limit of {limit} s; use a smaller panorama or fewer "
        "objects, or raise PANO3D_JOB_TIME_LIMIT",
    )
