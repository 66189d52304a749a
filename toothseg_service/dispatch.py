"""How a queued job reaches a worker: the embedded pool, or Celery over a broker."""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any, Protocol

from toothseg_jobs.settings import ServiceSettings
from toothseg_jobs.store import JobStore

log = logging.getLogger("toothseg.service.dispatch")


class Pool(Protocol):
    """What the embedded dispatcher needs of a worker pool
    (:class:`toothseg_worker.pool.EmbeddedPool`).
    """

    def start(self) -> None: ...

    def stop(self) -> None: ...

    def notify(self) -> None: ...

    def alive(self) -> int: ...


PoolFactory = Callable[[ServiceSettings, Any], Pool]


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
    """Jobs stay in SQLite; the in-process pool claims them.

    The pool is made by ``pool_factory(settings, store)``: the launcher
    (:func:`toothseg.serve.run_server`) passes :class:`toothseg_worker.pool.EmbeddedPool`,
    so the API never imports the worker package.
    """

    mode = "embedded"

    def __init__(
        self, settings: ServiceSettings, store: JobStore, pool_factory: PoolFactory
    ) -> None:
        from toothseg_jobs.store.sqlite import SQLiteJobStore

        if not isinstance(store, SQLiteJobStore):
            raise ValueError("the embedded mode needs the SQLite job store")
        self.store = store
        self.pool = pool_factory(settings, store)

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


class NoPoolDispatcher(Dispatcher):
    """An embedded-mode app built without workers (``create_app(start_workers=False)``: the
    OpenAPI export): jobs are stored and stay queued."""

    mode = "embedded"

    def __init__(self, store: JobStore) -> None:
        self.store = store

    def submit(self, job_id: str) -> None:
        pass

    def queue_check(self) -> str:
        self.store.ping()
        return "sqlite (no worker pool)"

    def local_workers(self) -> int:
        return 0


class CeleryDispatcher(Dispatcher):
    """Jobs are sent to Celery by name; the API never imports the task code."""

    mode = "celery"

    def __init__(self, settings: ServiceSettings) -> None:
        from toothseg_jobs.queue import make_celery

        self.settings = settings
        self.app: Any = make_celery(settings)

    def submit(self, job_id: str) -> None:
        from toothseg_jobs.queue import QUEUE, SEGMENT_TASK

        self.app.send_task(
            SEGMENT_TASK,
            args=[job_id],
            queue=QUEUE,
            retry=True,
            retry_policy={"max_retries": 2, "interval_start": 0.2},
        )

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


def make_dispatcher(
    settings: ServiceSettings, store: JobStore, pool_factory: PoolFactory | None = None
) -> Dispatcher:
    """The embedded dispatcher (needs ``pool_factory``) or the Celery one
    (``TOOTHSEG_BROKER_URL``).
    """
    if not settings.embedded:
        return CeleryDispatcher(settings)
    if pool_factory is None:
        return NoPoolDispatcher(store)
    return EmbeddedDispatcher(settings, store, pool_factory)
