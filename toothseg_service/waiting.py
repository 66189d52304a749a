"""``Prefer: wait=N`` (RFC 7240): answer as soon as a job is terminal, or after N seconds.

A request that waits holds no thread and no worker: it awaits an :class:`asyncio.Event` in
the API's event loop.  :class:`JobWaiters` sets those events when the job store reports a
transition into a terminal state (:meth:`toothseg_jobs.store.JobStore.watch_terminal`): the
SQLite store reports its own process's transitions and the embedded pool relays its
children's, the Redis store publishes every process's on a pub/sub channel.  A waiter also
re-reads the job every :data:`RECHECK_S` seconds (``TOOTHSEG_WAIT_RECHECK_S``), so a notification
lost with a broken
connection delays an answer by at most that long; it never loses one.
"""

from __future__ import annotations

import asyncio
import re
import time
from collections.abc import Awaitable, Callable
from typing import Any

from toothseg_jobs.store.base import TERMINAL_STATES

#: the longest wait honoured (seconds); larger values are capped to it
MAX_WAIT_S = 60
#: a waiting request re-reads its job at least this often (seconds), as a safety net
#: (``TOOTHSEG_WAIT_RECHECK_S``)
RECHECK_S = 1.0

_WAIT_RE = re.compile(r"^\s*wait\s*=\s*\"?([0-9]{1,9})\"?\s*$", re.IGNORECASE)


def preferred_wait(values: list[str]) -> int | None:
    """The ``wait`` preference of the ``Prefer`` header values, capped at :data:`MAX_WAIT_S`.

    Parameters
    ----------
    values : list of str
        Every ``Prefer`` header of the request (a header may list several preferences,
        separated by commas; parameters after ``;`` are ignored).

    Returns
    -------
    int or None
        Seconds to wait, or None when no valid ``wait`` preference was sent (RFC 7240: a
        preference the server cannot honour is ignored, not an error).
    """
    for value in values:
        for item in value.split(","):
            token = item.split(";", 1)[0]
            m = _WAIT_RE.match(token)
            if m:
                return min(int(m.group(1)), MAX_WAIT_S)
    return None


class JobWaiters:
    """Per-job events of the requests waiting in one event loop, set from any thread."""

    def __init__(self, loop: asyncio.AbstractEventLoop, recheck_s: float = RECHECK_S) -> None:
        self.loop = loop
        self.recheck_s = float(recheck_s)
        self._events: dict[str, set[asyncio.Event]] = {}
        self.released = False

    def notify(self, job_id: str) -> None:
        """Wake the requests waiting on ``job_id`` (thread-safe; cheap when none waits)."""
        if job_id in self._events:  # a racy read is fine: a missed wake-up is caught by the recheck
            try:
                self.loop.call_soon_threadsafe(self._wake, job_id)
            except RuntimeError:  # the loop is closed (shutdown)
                pass

    def _wake(self, job_id: str) -> None:
        for ev in self._events.get(job_id, ()):
            ev.set()

    def release_all(self) -> None:
        """Shutdown: every waiting request answers now with the state it has, and no new
        request waits (thread-safe)."""

        def _all() -> None:
            self.released = True
            for evs in self._events.values():
                for ev in evs:
                    ev.set()

        try:
            self.loop.call_soon_threadsafe(_all)
        except RuntimeError:
            pass

    def waiting(self) -> int:
        """How many requests wait now."""
        return sum(len(v) for v in self._events.values())

    async def wait_terminal(
        self,
        job_id: str,
        seconds: float,
        read: Callable[[], Awaitable[dict[str, Any] | None]],
        first: dict[str, Any] | None = None,
    ) -> dict[str, Any] | None:
        """The job once it is terminal, or as it is after ``seconds``.

        Parameters
        ----------
        job_id : str
        seconds : float
            How long to wait at most.
        read : callable
            Reads the job from the store (None once it is gone).
        first : dict, optional
            The job as the caller last read it (saves a read when it is already terminal).

        Returns
        -------
        dict or None
            The last job document read; None if the job disappeared while waiting.
        """
        job = first
        if job is not None and (job["state"] in TERMINAL_STATES or seconds <= 0):
            return job
        deadline = time.monotonic() + seconds
        ev = asyncio.Event()
        self._events.setdefault(job_id, set()).add(ev)
        try:
            while True:
                ev.clear()  # registered before the read: a transition after it sets ev
                job = await read()
                remaining = deadline - time.monotonic()
                if (
                    job is None
                    or job["state"] in TERMINAL_STATES
                    or remaining <= 0
                    or self.released
                ):
                    return job
                try:
                    await asyncio.wait_for(ev.wait(), timeout=min(remaining, self.recheck_s))
                except TimeoutError:
                    pass
        finally:
            evs = self._events.get(job_id)
            if evs is not None:
                evs.discard(ev)
                if not evs:
                    del self._events[job_id]


__all__ = ["MAX_WAIT_S", "RECHECK_S", "JobWaiters", "preferred_wait"]
