"""How a queued job reaches a worker: the embedded pool, or Celery over a broker."""

from __future__ import annotations

import logging
from typing import Any

from toothseg_jobs.settings import ServiceSettings
from toothseg_jobs.store import JobStore

log = logging.getLogger("toothseg.service.dispatch")


class Dispatcher:
    mode = "abstract"

    def start(self) -> None:  # noqa: B027 - optional hook
        pass

    def stop(self) -> None:  # noqa: B027 - optional hook
        pass

    def submit(self, job_id: str) -> None:
        raise NotImplementedError

    def queue_check(self) -> str:
        """Raise if the queue is unreachable; return a short description."""
        raise NotImplementedError

    def local_workers(self) -> int | None:
        """Worker processes owned by this process (embedded), None if not applicable."""
        return None


class EmbeddedDispatcher(Dispatcher):
    """Jobs stay in SQLite; the in-process pool claims them."""

    mode = "embedded"

    def __init__(self, settings: ServiceSettings, store: JobStore) -> None:
        from toothseg_jobs.store.sqlite import SQLiteJobStore
        from toothseg_worker.pool import EmbeddedPool

        if not isinstance(store, SQLiteJobStore):
            raise ValueError("the embedded mode needs the SQLite job store")
        self.store = store
        self.pool = EmbeddedPool(settings, store)

    def start(self) -> None:
        self.pool.start()

    def stop(self) -> None:
        self.pool.stop()

    def submit(self, job_id: str) -> None:
        self.pool.notify()

    def queue_check(self) -> str:
        self.store.ping()
        return "sqlite (embedded pool)"

    def local_workers(self) -> int:
        return self.pool.alive()


class CeleryDispatcher(Dispatcher):
    """Jobs are sent to Celery by name; the API never imports the task code."""

    mode = "celery"

    def __init__(self, settings: ServiceSettings) -> None:
        from toothseg_worker.celery import make_celery

        self.settings = settings
        self.app: Any = make_celery(settings)

    def submit(self, job_id: str) -> None:
        from toothseg_worker.celery import QUEUE, SEGMENT_TASK

        self.app.send_task(SEGMENT_TASK, args=[job_id], queue=QUEUE, retry=True,
                           retry_policy={"max_retries": 2, "interval_start": 0.2})

    def queue_check(self) -> str:
        url = self.settings.broker_url or ""
        if url.startswith(("redis://", "rediss://")):
            import redis

            r = redis.Redis.from_url(url, socket_timeout=2.0, socket_connect_timeout=2.0)
            try:
                r.ping()
            finally:
                r.close()
        else:
            with self.app.connection_for_write() as conn:
                conn.ensure_connection(max_retries=1)
        return "celery broker reachable"

    def stop(self) -> None:
        try:
            self.app.close()
        except Exception:
            pass


def make_dispatcher(settings: ServiceSettings, store: JobStore) -> Dispatcher:
    return EmbeddedDispatcher(settings, store) if settings.embedded else CeleryDispatcher(settings)
