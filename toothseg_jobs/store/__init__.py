"""Job stores: one interface (:class:`JobStore`), SQLite (embedded) and Redis (scale-out)."""

from __future__ import annotations

from toothseg_jobs.store.base import (
    ACTIVE_STATES,
    STATES,
    TERMINAL_STATES,
    JobStore,
    QueueFull,
    new_job_id,
)


def open_store(url: str, prefix: str = "toothseg:") -> JobStore:
    """Open the store named by ``url`` (``sqlite:///path`` or ``redis://host:port/db``)."""
    if url.startswith("sqlite://"):
        from toothseg_jobs.store.sqlite import SQLiteJobStore

        return SQLiteJobStore("/" + url[len("sqlite:///") :].lstrip("/"))
    if url.startswith(("redis://", "rediss://", "unix://")):
        from toothseg_jobs.store.redis import RedisJobStore

        return RedisJobStore(url, prefix=prefix)
    raise ValueError(f"unsupported store url {url!r}: use sqlite:///path or redis://host:port/db")


__all__ = [
    "ACTIVE_STATES",
    "STATES",
    "TERMINAL_STATES",
    "JobStore",
    "QueueFull",
    "new_job_id",
    "open_store",
]
