"""The Celery app of the scale-out mode: ``celery -A toothseg_worker worker --loglevel=INFO``.

Its configuration is :func:`toothseg_jobs.queue.make_celery`, shared with the API.
"""

from __future__ import annotations

from celery import Celery

from toothseg_jobs.queue import CALLBACK_TASK, QUEUE, SEGMENT_TASK, make_celery
from toothseg_jobs.settings import get_settings

__all__ = ["CALLBACK_TASK", "QUEUE", "SEGMENT_TASK", "app", "make_celery"]

app = make_celery(get_settings()) if get_settings().broker_url else Celery("toothseg-unconfigured")
