"""Celery tasks: thin wrappers that claim a job in the store and call the shared runner.

Worker liveness is a heartbeat per process in the store (``<nodename>:<pid>``).  Each
worker's main process also runs a reaper: jobs ``running`` under an owner whose heartbeat
has expired (a worker killed with SIGKILL) are requeued and re-sent, or failed after
``max_attempts``.  Celery's own redelivery (acks_late + reject_on_worker_lost + the
visibility timeout) may deliver the same job again; the claim is a compare-and-set, so a
job runs at most once at a time and a finished job is never run again.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
from typing import Any

from celery import signals

from toothseg_jobs.maintenance import (
    deliver_job_callback,
    pump_callbacks,
    reap_dead_jobs,
    recover_dead_job,
)
from toothseg_jobs.queue import CALLBACK_TASK, SEGMENT_TASK
from toothseg_jobs.settings import get_settings
from toothseg_jobs.storage import Storage
from toothseg_jobs.store import JobStore, open_store
from toothseg_worker.celery import app
from toothseg_worker.runner import load_model_or_error, lower_priority, run_job

log = logging.getLogger("toothseg.worker.tasks")

_proc: dict[str, Any] = {}
_lock = threading.Lock()


def _process_state(hostname: str | None = None) -> dict[str, Any]:
    """Per-process store, storage, model and heartbeat thread (created on first use)."""
    with _lock:
        if _proc.get("pid") == os.getpid():
            return _proc
        _proc.clear()
        settings = get_settings()
        lower_priority(settings)
        store = open_store(settings.resolved_store_url, settings.redis_prefix)
        model, model_error = load_model_or_error(settings)
        node = hostname or socket.gethostname()
        _proc.update(
            pid=os.getpid(),
            settings=settings,
            store=store,
            storage=Storage(settings.data_dir),
            model=model,
            model_error=model_error,
            owner=f"{node}:{os.getpid()}",
            info={
                "kind": "celery",
                "pid": os.getpid(),
                "node": node,
                "model_loaded": model is not None,
                "model_error": model_error,
                "jobs_done": 0,
                "current_job": None,
            },
        )
        _start_heartbeat(_proc)
        return _proc


def _start_heartbeat(proc: dict[str, Any]) -> None:
    settings = proc["settings"]
    store: JobStore = proc["store"]
    stop = threading.Event()
    proc["beat_stop"] = stop

    def beat() -> None:
        n = 0
        while not stop.is_set():
            try:
                store.heartbeat(proc["owner"], dict(proc["info"]), settings.worker_dead_after_s)
                if n % 2 == 0:
                    reap(store)
                pump_callbacks(
                    store, settings, lambda jid: deliver_callback.apply_async(args=[jid])
                )
            except Exception:
                log.exception("heartbeat/reaper failed")
            n += 1
            stop.wait(settings.worker_heartbeat_s)

    threading.Thread(target=beat, name="toothseg-heartbeat", daemon=True).start()


def reap(store: JobStore) -> list[str]:
    """Requeue (and re-send) or fail the jobs of dead workers; returns the job ids touched."""
    return reap_dead_jobs(
        store, get_settings().max_attempts, lambda jid: segment_job.apply_async(args=[jid])
    )


@signals.worker_ready.connect
def _on_ready(sender: Any = None, **_: Any) -> None:
    # solo/threads pools run tasks in this process; prefork children start their own beat
    _process_state(getattr(sender, "hostname", None))


@signals.worker_process_init.connect
def _on_child(**_: Any) -> None:
    _process_state(None)


@signals.worker_shutdown.connect
def _on_shutdown(**_: Any) -> None:
    if _proc.get("pid") == os.getpid():
        _proc["beat_stop"].set()
        _proc["store"].forget_worker(_proc["owner"])


def _claim(
    store: JobStore, job_id: str, owner: str, max_attempts: int
) -> tuple[str, dict[str, Any] | None]:
    """('run', job) | ('skip', None) | ('later', None)."""
    job = store.get(job_id)
    if job is None or job["state"] in ("succeeded", "failed", "canceled"):
        return "skip", None
    if job["state"] == "queued":
        claimed = store.claim(job_id, owner)
        return ("run", claimed) if claimed else ("later", None)
    # running: ours to take over only if its owner is dead (a redelivered message)
    alive = {w["id"] for w in store.workers()}
    if job.get("owner") in alive:
        return "later", None
    done = recover_dead_job(
        store, job, f"worker {job.get('owner')} died (message redelivered)", max_attempts
    )
    if done is not None and done["state"] == "queued":
        claimed = store.claim(job_id, owner)
        return ("run", claimed) if claimed else ("later", None)
    return "skip", None


@app.task(name=SEGMENT_TASK, bind=True, max_retries=None)
def segment_job(self: Any, job_id: str) -> dict[str, str] | None:
    """Run one job (segmentation, or a mesh's partition pre-computation); returns the
    files it wrote (relative to the storage root)."""
    st = _process_state(self.request.hostname)
    settings, store, storage = st["settings"], st["store"], st["storage"]
    verdict, job = _claim(store, job_id, st["owner"], settings.max_attempts)
    if verdict == "skip":
        return None
    if verdict == "later":
        cur = store.get(job_id)
        if cur is not None and cur["state"] == "running" and cur.get("owner") != st["owner"]:
            raise self.retry(countdown=settings.worker_dead_after_s, max_retries=50)
        return None
    assert job is not None
    st["info"]["current_job"] = job_id
    try:
        done = run_job(job, st["owner"], store, storage, settings, st["model"], st["model_error"])
    finally:
        st["info"]["current_job"] = None
        st["info"]["jobs_done"] += 1
    if done is None:
        return None
    # a callback became due with the terminal transition; a pump (here or in the API) sends it
    if done["state"] != "succeeded":
        return None
    if done.get("kind") == "mesh":
        return {"partition": str(storage.partition_path(job_id).relative_to(storage.root))}
    return {
        fmt: str(storage.result_path(job_id, fmt).relative_to(storage.root))
        for fmt in done.get("formats", [])
    }


@app.task(name=CALLBACK_TASK, bind=True, acks_late=True)
def deliver_callback(self: Any, job_id: str) -> str | None:
    """Deliver a callback claimed by a pump (the claim's lease covers the retries)."""
    st = _process_state(self.request.hostname)
    outcome = deliver_job_callback(job_id, st["store"], st["settings"])
    return None if outcome is None else str(outcome["state"])


__all__ = ["deliver_callback", "reap", "segment_job"]
