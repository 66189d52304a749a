"""The job-store interface shared by the SQLite and Redis implementations.

A job is a JSON document (a ``dict``) with at least ``id``, ``state``,
``created_at`` and ``owner``.  All state changes go through :meth:`JobStore.update`,
a compare-and-set on the current state (and optionally the owner), so API
processes and workers never overwrite each other's transitions.  Nothing about a
job is kept in API memory.
"""

from __future__ import annotations

import logging
import os
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any

STATES = ("queued", "running", "succeeded", "failed", "canceled")
ACTIVE_STATES = ("queued", "running")
TERMINAL_STATES = ("succeeded", "failed", "canceled")

#: upper bounds (seconds) of the stage-duration histogram
STAGE_BUCKETS = (0.01, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, float("inf"))

Job = dict[str, Any]

#: called with a job id after a transition of that job into a terminal state committed
TerminalListener = Callable[[str], None]

_log = logging.getLogger("toothseg.service.store")


class QueueFull(Exception):
    """:meth:`JobStore.create` refused a queued job: ``queued`` jobs already wait."""

    def __init__(self, queued: int) -> None:
        super().__init__(f"{queued} jobs queued")
        self.queued = queued


def new_job_id() -> str:
    """A 24-hex-digit id that sorts by creation time (ns clock + 32 random bits)."""
    return f"{time.time_ns():016x}{os.urandom(4).hex()}"


def bucket_label(le: float) -> str:
    return "+Inf" if le == float("inf") else repr(le)


class JobStore(ABC):
    """Persistent job state; safe to use from several threads and processes."""

    kind = "abstract"
    #: whether :meth:`watch_terminal` sees transitions made by other processes
    notifies_other_processes = False

    # --- terminal-state notifications ------------------------------------------------------------
    # ``Prefer: wait`` answers as soon as a job is terminal.  Every transition into a terminal
    # state goes through :meth:`update`, which calls the listeners added here (in the process
    # that made the transition) after it committed.  The Redis store also publishes the id, so
    # :meth:`watch_terminal` sees the transitions of every process; the embedded pool forwards
    # its children's transitions to the API process itself (``toothseg_worker.pool``).

    def add_terminal_listener(self, listener: TerminalListener) -> None:
        """Call ``listener(job_id)`` after each transition into a terminal state made through
        this store object (any thread)."""
        self.__dict__.setdefault("_terminal_listeners", []).append(listener)

    def _notify_terminal(self, job_id: str) -> None:
        for listener in list(self.__dict__.get("_terminal_listeners", ())):
            try:
                listener(job_id)
            except Exception:  # a listener never breaks a state transition
                _log.exception("terminal listener failed for job %s", job_id)

    def watch_terminal(self, listener: TerminalListener) -> Callable[[], None]:
        """Call ``listener(job_id)`` for terminal transitions made by any process, where the
        store can publish them (Redis); else only this object's own (:meth:`add_terminal_listener`).
        Returns a function that stops watching."""
        self.add_terminal_listener(listener)

        def stop() -> None:
            listeners = self.__dict__.get("_terminal_listeners", [])
            if listener in listeners:
                listeners.remove(listener)

        return stop

    # --- jobs ----------------------------------------------------------------------------------
    @abstractmethod
    def create(self, job: Job, max_queued: int | None = None) -> None:
        """Insert a new job (its ``id`` must be new).

        With ``max_queued``, a ``queued`` job is admitted only while fewer than that many jobs
        are queued; counting and inserting are one atomic step (a SQLite transaction, a Redis
        Lua script), so concurrent submissions cannot overshoot the limit.

        Raises
        ------
        QueueFull
            The queue already holds ``max_queued`` jobs.
        """

    @abstractmethod
    def get(self, job_id: str) -> Job | None:
        """The job document, or None when unknown."""

    @abstractmethod
    def update(
        self,
        job_id: str,
        fields: dict[str, Any],
        expect_states: tuple[str, ...] | None = None,
        expect_owner: str | None = None,
    ) -> Job | None:
        """Merge ``fields`` into the job if its state is in ``expect_states`` (and its owner is
        ``expect_owner``, when given).  Returns the updated job, or None if the job is unknown
        or the condition failed."""

    @abstractmethod
    def delete(self, job_id: str) -> bool:
        """Remove the job record; True if it existed."""

    @abstractmethod
    def page(
        self,
        limit: int,
        cursor: str | None = None,
        state: str | None = None,
        principal: str | None = None,
    ) -> tuple[list[Job], str | None]:
        """Newest first; returns (jobs, next cursor or None).  ``principal`` keeps only the jobs
        that key created (tenancy)."""

    # --- callbacks -----------------------------------------------------------------------------
    # Every transition of a job with a ``callback_url`` into a terminal state puts its id on the
    # durable "callback due" list in the same atomic step as the transition (in ``update``), so
    # whatever finishes a job -- the runner, a cancel, the time limit, the reaper -- exactly
    # one callback becomes due.  Deliverers claim due ids with a lease.

    @abstractmethod
    def claim_due_callbacks(self, now: float, lease_s: float, limit: int = 16) -> list[str]:
        """Ids whose callback is due (not claimed, or whose claim's lease ran out); claims them
        until ``now + lease_s``, atomically, so two deliverers never get the same id."""

    @abstractmethod
    def callback_done(self, job_id: str) -> None:
        """The callback of ``job_id`` was delivered or given up: take it off the due list."""

    @abstractmethod
    def counts(self) -> dict[str, int]:
        """Number of jobs in each state (every state present)."""

    @abstractmethod
    def ids_in_state(self, state: str) -> list[str]:
        """Ids of the jobs in ``state``, oldest first."""

    @abstractmethod
    def expired(self, now: float) -> list[str]:
        """Ids of finished jobs whose ``expires_at`` is before ``now``."""

    def claim(self, job_id: str, owner: str) -> Job | None:
        """Move a queued job to running under ``owner``; None if it is not queued."""
        job = self.get(job_id)
        if job is None:
            return None
        now = time.time()
        return self.update(
            job_id,
            {
                "state": "running",
                "owner": owner,
                "attempts": int(job.get("attempts", 0)) + 1,
                "started_at": now,
                "updated_at": now,
                "stage": "starting",
                "progress": 0.0,
            },
            expect_states=("queued",),
        )

    # --- idempotency ---------------------------------------------------------------------------
    @abstractmethod
    def idempotency_put(
        self, key: str, payload_hash: str, job_id: str, ttl_s: float
    ) -> tuple[str, str]:
        """Record ``key -> (payload_hash, job_id)`` unless the key exists; returns the stored pair
        (the existing one if the key was already used)."""

    @abstractmethod
    def idempotency_drop(self, key: str) -> None:
        """Forget a key (used when the job it points to could not be created)."""

    # --- workers -------------------------------------------------------------------------------
    @abstractmethod
    def heartbeat(self, worker_id: str, info: dict[str, Any], ttl_s: float) -> None:
        """Record that ``worker_id`` is alive for the next ``ttl_s`` seconds."""

    @abstractmethod
    def workers(self) -> list[dict[str, Any]]:
        """Workers whose heartbeat has not expired (each with ``id`` and its info)."""

    @abstractmethod
    def forget_worker(self, worker_id: str) -> None:
        """Drop a worker's heartbeat (clean shutdown)."""

    # --- metrics -------------------------------------------------------------------------------
    @abstractmethod
    def record_stage_timings(self, timings_ms: dict[str, float]) -> None:
        """Add one job's stage durations to the histograms."""

    @abstractmethod
    def stage_stats(self) -> dict[str, dict[str, Any]]:
        """``{stage: {"count": n, "sum": seconds, "buckets": {le_label: cumulative n}}}``."""

    # --- plumbing ------------------------------------------------------------------------------
    @abstractmethod
    def ping(self) -> None:
        """Raise if the store cannot be reached."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release connections."""

    def dead_owner_jobs(self) -> list[Job]:
        """Running jobs whose owner has no live heartbeat."""
        alive = {w["id"] for w in self.workers()}
        out = []
        for jid in self.ids_in_state("running"):
            job = self.get(jid)
            if job is not None and job.get("state") == "running" and job.get("owner") not in alive:
                out.append(job)
        return out


def histogram_increments(timings_ms: dict[str, float]) -> list[tuple[str, str, float]]:
    """(stage, field, increment) triples for one job: ``count``, ``sum`` and bucket fields."""
    out: list[tuple[str, str, float]] = []
    for stage, ms in timings_ms.items():
        if stage == "total":
            continue
        s = float(ms) / 1e3
        out.append((stage, "count", 1))
        out.append((stage, "sum", s))
        for le in STAGE_BUCKETS:
            if s <= le:
                out.append((stage, "le:" + bucket_label(le), 1))
    return out


def stats_from_fields(rows: list[tuple[str, str, float]]) -> dict[str, dict[str, Any]]:
    """Fold (stage, field, value) rows into :meth:`JobStore.stage_stats` form."""
    out: dict[str, dict[str, Any]] = {}
    for stage, fld, val in rows:
        st = out.setdefault(
            stage,
            {"count": 0, "sum": 0.0, "buckets": {bucket_label(le): 0 for le in STAGE_BUCKETS}},
        )
        if fld == "count":
            st["count"] = int(val)
        elif fld == "sum":
            st["sum"] = float(val)
        elif fld.startswith("le:"):
            st["buckets"][fld[3:]] = int(val)
    return out
