"""Celery configuration: Redis broker and result backend, JSON only, settings for jobs
that run for minutes, and the `cpu` / `gpu` queues.

The worker's app is `worker.celery_app.app`; the API builds its own producer with
`make_celery(settings)` and sends tasks by name, so it never loads the pipeline stages or their models.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from celery import Celery
from kombu import Exchange, Queue

from service.settings import Settings

if TYPE_CHECKING:
    from pipeline.config import PipelineConfig

#: The task that runs one job; the API sends it by this name.
RUN_JOB = "pano3d.run_job"
CPU_QUEUE, GPU_QUEUE = "cpu", "gpu"


def make_celery(settings: Settings, results: bool = True) -> Celery:
    """`results=False`: a producer that never reads task results (the API: a job's state is
    its record). Celery's Redis result backend subscribes to every sent task's result
    channel, and unsubscribes again, two more round trips per submission; without a
    backend in the sending app there are none, and the worker's app still stores results."""
    app = Celery("pano3d", broker=settings.redis_url, backend=settings.redis_url if results else None)
    # Celery reads the visibility timeout in three places; they must agree
    # (celery#7651, #9339) and exceed the hard time limit (see Settings).
    transport = {"visibility_timeout": settings.visibility_timeout}
    app.conf.update(
        task_serializer="json",
        result_serializer="json",
        accept_content=["json"],
        result_accept_content=["json"],
        # A job is acked only when it has finished, and requeued when the process
        # running it dies, so a killed worker's job is picked up again; the job
        # record counts attempts and fails a job that keeps killing workers.
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        worker_prefetch_multiplier=1,
        task_soft_time_limit=settings.soft_time_limit,
        task_time_limit=settings.hard_time_limit,
        worker_max_tasks_per_child=settings.worker_max_tasks_per_child,
        # A pool process reports "up" only after worker_process_init has imported the
        # default backends; on a loaded machine that takes longer than Celery's 4 s,
        # and Celery would kill and restart every new pool process forever.
        worker_proc_alive_timeout=60.0,
        worker_cancel_long_running_tasks_on_connection_loss=True,
        broker_transport_options=transport,
        result_backend_transport_options=transport,
        visibility_timeout=settings.visibility_timeout,
        broker_connection_retry_on_startup=True,
        result_expires=settings.event_retention,
        # Each queue needs its own exchange and key: bare Queue(name)s would all get the
        # default queue's, and a message for one queue would land in both.
        task_queues=tuple(Queue(q, Exchange(q), routing_key=q) for q in (CPU_QUEUE, GPU_QUEUE)),
        task_default_queue=CPU_QUEUE,
        # Job state lives in the job record; Celery's own events are not needed.
        worker_send_task_events=False,
        task_send_sent_event=False,
    )
    return app


def queue_for(config: PipelineConfig) -> str:
    """`gpu` when any backend the config selects declares `device="cuda"` or the config's
    `device` setting asks for CUDA, else `cpu` (`device=auto` runs wherever it lands).

    Raises Pano3DError naming the alternatives when a backend name is unknown, so a
    typo in `options` is a 422 at submission instead of a failed job.
    """
    from pipeline import registry
    from pipeline.errors import Pano3DError

    queue = GPU_QUEUE if config.device.startswith("cuda") else CPU_QUEUE
    for stage in registry.STAGES:
        name = getattr(getattr(config, stage, None), "backend", None)
        if name is None:
            continue
        try:
            backend = registry.get(stage, name)
        except KeyError as exc:
            raise Pano3DError(f"options: {exc.args[0]}") from None
        if backend.device == "cuda":  # declared at registration (pipeline.registry.Backend)
            queue = GPU_QUEUE
    return queue
