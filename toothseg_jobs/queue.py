"""The queue of the scale-out mode: task names, queue name and the Celery configuration.

The API sends tasks by name (:class:`toothseg_service.dispatch.CeleryDispatcher`) and the
workers consume them (:mod:`toothseg_worker.celery`); both build their Celery app here,
so neither imports the other.  Configuration comes from
:class:`toothseg_jobs.settings.ServiceSettings` (``TOOTHSEG_*``): late acks with
reject-on-worker-lost, prefetch 1, soft and hard time limits, a Redis visibility timeout
above the hard limit, ``max_memory_per_child`` and JSON only.  Task arguments are job ids;
task results are file paths; job state lives in the job store.
"""

from __future__ import annotations

from celery import Celery

from toothseg_jobs.settings import ServiceSettings

SEGMENT_TASK = "toothseg.segment"
CALLBACK_TASK = "toothseg.callback"
QUEUE = "toothseg"


def make_celery(settings: ServiceSettings) -> Celery:
    if not settings.broker_url:
        raise ValueError("TOOTHSEG_BROKER_URL is not set: the Celery app needs a broker")
    app = Celery("toothseg", broker=settings.broker_url, include=["toothseg_worker.tasks"])
    app.conf.update(
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        worker_prefetch_multiplier=1,
        task_soft_time_limit=settings.task_soft_time_limit_s,
        task_time_limit=settings.task_time_limit_s,
        broker_transport_options={
            "visibility_timeout": settings.visibility_timeout_s,
            "global_keyprefix": settings.redis_prefix + "celery:",
        },
        worker_max_memory_per_child=settings.max_memory_per_child_kb,
        worker_max_tasks_per_child=settings.max_jobs_per_child,
        task_serializer="json",
        accept_content=["json"],
        result_serializer="json",
        task_ignore_result=True,
        result_backend=None,
        task_default_queue=QUEUE,
        task_routes={SEGMENT_TASK: {"queue": QUEUE}, CALLBACK_TASK: {"queue": QUEUE}},
        broker_connection_retry_on_startup=True,
        worker_send_task_events=False,
        worker_hijack_root_logger=False,
        worker_cancel_long_running_tasks_on_connection_loss=True,
    )
    return app
