"""Housekeeping that must run somewhere even when no worker is alive: the reaper and the
callback pump.

- :func:`reap_dead_jobs` finds jobs ``running`` under an owner whose heartbeat has expired
  (a worker killed with SIGKILL, a machine gone) and requeues them (re-sending them with
  ``resubmit``) or fails them as ``worker-lost`` after ``max_attempts``.
- :func:`pump_callbacks` claims the callbacks that became due (every terminal transition
  of a job with a ``callback_url`` puts one on the store's due list) and hands each to
  ``deliver``.

:class:`Maintenance` runs both every ``worker_heartbeat_s`` in a thread.  The API process
runs one in both modes, and so does every Celery worker; claims and transitions are
compare-and-set in the store, so several of them never act twice on the same job.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from toothseg_jobs.callbacks import callback_body, deliver
from toothseg_jobs.problems import problem
from toothseg_jobs.settings import ServiceSettings
from toothseg_jobs.store import JobStore
from toothseg_jobs.store.base import Job
from toothseg_jobs.views import public_job

log = logging.getLogger("toothseg.worker.maintenance")


def recover_dead_job(store: JobStore, job: Job, reason: str, max_attempts: int) -> Job | None:
    """A job's worker died: requeue it, or fail it once it has used up ``max_attempts``."""
    now = time.time()
    attempts = int(job.get("attempts", 0))
    if job.get("cancel_requested"):
        fields: dict[str, Any] = {
            "state": "canceled",
            "finished_at": now,
            "updated_at": now,
            "stage": None,
        }
    elif attempts >= max_attempts:
        fields = {
            "state": "failed",
            "finished_at": now,
            "updated_at": now,
            "stage": None,
            "error": problem(
                500,
                f"the worker running this job died {attempts} time(s); last: {reason}",
                code="worker-lost",
                title="Worker lost",
            ),
        }
    else:
        fields = {
            "state": "queued",
            "owner": None,
            "stage": None,
            "progress": 0.0,
            "updated_at": now,
            "requeued_reason": reason,
        }
    if fields["state"] != "queued":
        fields["expires_at"] = now + float(job.get("ttl_s") or 86400.0)
    return store.update(
        job["id"], fields, expect_states=("running",), expect_owner=job.get("owner")
    )


def callback_payload(job: Job, settings: ServiceSettings) -> bytes:
    return callback_body(public_job(job, (settings.public_url or "").rstrip("/")))


def callback_lease_s(settings: ServiceSettings) -> float:
    """How long a deliverer holds a claimed callback: every attempt timing out, every backoff,
    plus a margin.  A deliverer that dies lets the callback become due again after this."""
    n = int(settings.callback_attempts)
    backoff = float(settings.callback_backoff_s) * (2 ** max(n - 1, 0) - 1)
    return n * float(settings.callback_timeout_s) + backoff + 30.0


def deliver_job_callback(
    job_id: str, store: JobStore, settings: ServiceSettings
) -> dict[str, Any] | None:
    """Deliver the callback of a finished job (blocking, with retries), record the outcome and
    take it off the due list.  A callback already delivered or given up is not sent again."""
    job = store.get(job_id)
    if (
        job is None
        or not job.get("callback_url")
        or job.get("state") not in ("succeeded", "failed", "canceled")
    ):
        store.callback_done(job_id)
        return None
    if (job.get("callback") or {}).get("state") in ("delivered", "failed"):
        store.callback_done(job_id)  # done by a deliverer whose lease ran out: never twice
        return None
    outcome = deliver(
        job["callback_url"],
        callback_payload(job, settings),
        settings.callback_secret,
        settings.callback_allowlist,
        settings.callback_attempts,
        settings.callback_backoff_s,
        settings.callback_timeout_s,
    )
    store.update(job_id, {"callback": outcome})
    store.callback_done(job_id)
    return outcome


def reap_dead_jobs(
    store: JobStore, max_attempts: int, resubmit: Callable[[str], None] | None = None
) -> list[str]:
    """Requeue (and ``resubmit``) or fail the running jobs of dead owners; returns their ids."""
    touched = []
    for job in store.dead_owner_jobs():
        done = recover_dead_job(
            store, job, f"worker {job.get('owner')} stopped sending heartbeats", max_attempts
        )
        if done is None:
            continue
        touched.append(job["id"])
        log.warning("job %s of dead worker %s -> %s", job["id"], job.get("owner"), done["state"])
        if done["state"] == "queued" and resubmit is not None:
            try:
                resubmit(job["id"])
            except Exception:  # the job stays queued; Celery's redelivery or a later send runs it
                log.exception("could not re-send job %s", job["id"])
    return touched


def pump_callbacks(
    store: JobStore, settings: ServiceSettings, deliver: Callable[[str], object], limit: int = 16
) -> list[str]:
    """Claim the due callbacks (with a lease) and pass each id to ``deliver``."""
    ids = store.claim_due_callbacks(time.time(), callback_lease_s(settings), limit)
    for jid in ids:
        deliver(jid)
    return ids


class Maintenance:
    """The reaper and the callback pump in a daemon thread.

    Parameters
    ----------
    store, settings
        The job store and the process settings.
    resubmit : callable, optional
        Sends a requeued job to the workers again (Celery: ``send_task``; embedded: wake the pool).
    reap : bool
        Run the reaper (on by default).
    """

    def __init__(
        self,
        store: JobStore,
        settings: ServiceSettings,
        resubmit: Callable[[str], None] | None = None,
        reap: bool = True,
    ) -> None:
        self.store, self.settings, self.resubmit, self.reap = store, settings, resubmit, reap
        self._stop = threading.Event()
        self._pool = ThreadPoolExecutor(max_workers=4, thread_name_prefix="toothseg-callback")
        self._thread = threading.Thread(target=self._run, name="toothseg-maintenance", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self._pool.shutdown(wait=False, cancel_futures=True)

    def tick(self) -> None:
        if self.reap:
            reap_dead_jobs(self.store, self.settings.max_attempts, self.resubmit)
        pump_callbacks(self.store, self.settings, self._deliver)

    def _deliver(self, job_id: str) -> None:
        self._pool.submit(self._deliver_now, job_id)

    def _deliver_now(self, job_id: str) -> None:
        try:
            deliver_job_callback(job_id, self.store, self.settings)
        except Exception:  # the lease runs out and the callback is claimed again
            log.exception("callback of job %s failed", job_id)

    def _run(self) -> None:
        interval = min(float(self.settings.worker_heartbeat_s), 1.0)
        while not self._stop.wait(interval):
            try:
                self.tick()
            except Exception:
                log.exception("maintenance tick failed")
