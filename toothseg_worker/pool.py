"""The embedded worker pool: worker processes inside `toothseg serve`, fed from SQLite.

The API process owns an :class:`EmbeddedPool`.  It spawns ``settings.workers`` child
processes; each loads the model once, then loops: claim the oldest queued job from the
store, run it, repeat (recycling itself after ``max_jobs_per_child`` jobs).  A
supervisor thread in the API process restarts children that exit and hands the job of a
child that died back to the queue (or fails it after ``max_attempts``).  At start-up every
job left ``running`` by a previous process is recovered the same way, and ``queued``
jobs simply wait for the new children: a restart loses no job.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import signal
import threading
import time
import uuid
from typing import Any

from toothseg_jobs.maintenance import recover_dead_job
from toothseg_jobs.problems import problem
from toothseg_jobs.settings import ServiceSettings
from toothseg_jobs.storage import Storage
from toothseg_jobs.store import open_store
from toothseg_jobs.store.sqlite import SQLiteJobStore
from toothseg_worker.runner import load_model_or_error, lower_priority, run_job

log = logging.getLogger("toothseg.worker.pool")
_CTX = mp.get_context("spawn")


def _child_main(
    settings_json: str, worker_id: str, doorbell: Any, stop: Any, events: Any = None
) -> None:
    """Entry point of one embedded worker process."""
    # the parent decides when we stop (stop event, then SIGKILL for stragglers), so a
    # SIGTERM/Ctrl-C sent to the whole process group lets the current job finish
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    parent = os.getppid()
    settings = ServiceSettings.model_validate_json(settings_json)
    lower_priority(settings)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    store = open_store(settings.resolved_store_url, settings.redis_prefix)
    assert isinstance(store, SQLiteJobStore)
    if events is not None:  # tell the API process at once when a job ends (Prefer: wait)
        store.add_terminal_listener(events.put)
    storage = Storage(settings.data_dir)
    state: dict[str, Any] = {
        "jobs_done": 0,
        "current_job": None,
        "pid": os.getpid(),
        "kind": "embedded",
    }
    model, model_error = load_model_or_error(settings)
    state["model_loaded"] = model is not None
    state["model_error"] = model_error
    state["model"] = getattr(model, "name", None)
    beat_stop = threading.Event()

    def beat() -> None:
        while not beat_stop.is_set():
            try:
                store.heartbeat(worker_id, dict(state), settings.worker_dead_after_s)
            except Exception:
                log.exception("heartbeat failed")
            beat_stop.wait(settings.worker_heartbeat_s)

    threading.Thread(target=beat, name="heartbeat", daemon=True).start()

    try:
        while not stop.is_set():
            if os.getppid() != parent:  # the server died without stopping us: exit, the
                break  # next server start resumes whatever is left
            job = store.claim_next(worker_id)
            if job is None:
                if doorbell.wait(0.5):
                    doorbell.clear()
                continue
            state["current_job"] = job["id"]
            store.heartbeat(worker_id, dict(state), settings.worker_dead_after_s)
            # the callback (if any) became due in the store with the terminal transition; the
            # API process's callback pump delivers it (toothseg_jobs.maintenance)
            run_job(job, worker_id, store, storage, settings, model, model_error)
            state["current_job"] = None
            state["jobs_done"] += 1
            if state["jobs_done"] >= settings.max_jobs_per_child:
                log.info("worker %s recycles after %d jobs", worker_id, state["jobs_done"])
                break
    finally:
        beat_stop.set()
        store.forget_worker(worker_id)
        store.close()


class EmbeddedPool:
    """Supervised worker processes sharing the SQLite store with the API."""

    def __init__(self, settings: ServiceSettings, store: SQLiteJobStore) -> None:
        self.settings = settings
        self.store = store
        self.doorbell = _CTX.Event()
        self.stop_event = _CTX.Event()
        #: ids of the jobs the children moved to a terminal state, relayed to the API
        #: process's store listeners by a reader thread (``Prefer: wait`` answers at once)
        self.events = _CTX.SimpleQueue()
        self._relay: threading.Thread | None = None
        self.children: dict[str, Any] = {}
        #: children whose heartbeat was seen, and those killed for going silent
        self._seen: set[str] = set()
        self._silent: set[str] = set()
        self._supervisor: threading.Thread | None = None
        self._halt = threading.Event()
        self.recovered: list[dict[str, Any]] = []

    # --- lifecycle -----------------------------------------------------------------------------
    def start(self) -> None:
        self.store.forget_all_workers()
        for job in self.store.dead_owner_jobs():
            done = recover_dead_job(
                self.store,
                job,
                "the server restarted while the job was running",
                self.settings.max_attempts,
            )
            if done is not None:
                self.recovered.append({"id": job["id"], "state": done["state"]})
                log.warning(
                    "recovered job %s left running by a previous process -> %s",
                    job["id"],
                    done["state"],
                )
        self._relay = threading.Thread(target=self._relay_events, name="pool-events", daemon=True)
        self._relay.start()
        for _ in range(self.settings.workers):
            self._spawn()
        self._supervisor = threading.Thread(
            target=self._supervise, name="pool-supervisor", daemon=True
        )
        self._supervisor.start()

    def stop(self, grace_s: float = 5.0) -> None:
        self._halt.set()
        self.stop_event.set()
        self.doorbell.set()
        deadline = time.monotonic() + grace_s
        for proc in self.children.values():
            proc.join(max(0.0, deadline - time.monotonic()))
        for wid, proc in self.children.items():
            if proc.is_alive():
                log.warning(
                    "worker %s did not stop in %.0fs; terminating (its job is resumed "
                    "at next start)",
                    wid,
                    grace_s,
                )
                proc.kill()
                proc.join(2.0)
        if self._supervisor is not None:
            self._supervisor.join(2.0)
        if self._relay is not None:
            self.events.put(None)
            self._relay.join(2.0)

    def notify(self) -> None:
        """Wake idle workers (a job was queued)."""
        self.doorbell.set()

    def alive(self) -> int:
        return sum(1 for p in self.children.values() if p.is_alive())

    # --- internals -----------------------------------------------------------------------------
    def _spawn(self) -> None:
        wid = f"embedded-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        proc = _CTX.Process(
            target=_child_main,
            args=(
                self.settings.model_dump_json(),
                wid,
                self.doorbell,
                self.stop_event,
                self.events,
            ),
            name=wid,
            daemon=True,
        )
        proc.start()
        self.children[wid] = proc

    def _kill_silent(self) -> None:
        """Kill a child that stopped sending heartbeats (hung, or stopped by a signal).

        Alive, it would keep its job running for ever; stopped inside a write, it holds the
        SQLite store's lock, so that no other process (the reaper included) can write. Killed,
        its lock goes with it, and the next tick fails or requeues its job as worker-lost and
        spawns a new child. A child counts only once its first heartbeat was seen (loading
        the model takes a while).
        """
        live = {w["id"] for w in self.store.workers()}
        for wid, proc in self.children.items():
            if wid in live:
                self._seen.add(wid)
            elif wid in self._seen and wid not in self._silent and proc.is_alive():
                log.error("worker %s stopped sending heartbeats: killing it", wid)
                self._silent.add(wid)
                proc.kill()

    def _relay_events(self) -> None:
        while True:
            try:
                job_id = self.events.get()
            except (EOFError, OSError):
                return
            if job_id is None:
                return
            self.store._notify_terminal(str(job_id))

    def _enforce_time_limit(self) -> None:
        """Fail a job that ran past ``task_time_limit_s`` and kill its worker (it is respawned)."""
        limit = float(self.settings.task_time_limit_s)
        now = time.time()
        for jid in self.store.ids_in_state("running"):
            job = self.store.get(jid)
            if job is None or job.get("owner") not in self.children:
                continue
            if now - float(job.get("started_at") or now) <= limit:
                continue
            done = self.store.update(
                jid,
                {
                    "state": "failed",
                    "finished_at": now,
                    "updated_at": now,
                    "stage": None,
                    "expires_at": now + float(job.get("ttl_s") or self.settings.result_ttl_s),
                    "error": problem(
                        500,
                        f"the job ran past the worker's time limit of {limit:g} s",
                        code="time-limit",
                        title="Time limit exceeded",
                    ),
                },
                expect_states=("running",),
                expect_owner=job["owner"],
            )
            if done is not None:
                log.error("job %s exceeded %g s; killing worker %s", jid, limit, job["owner"])
                self.children[job["owner"]].kill()

    def _supervise(self) -> None:
        while not self._halt.wait(0.5):
            # every tick: a job is failed at most half a second past its limit (checking
            # every 2 s let a 2 s job beat a 0.5 s limit)
            try:
                self._enforce_time_limit()
            except Exception:
                log.exception("time-limit check failed")
            try:
                self._kill_silent()
            except Exception:
                log.exception("heartbeat check failed")
            for wid, proc in list(self.children.items()):
                if proc.is_alive():
                    continue
                proc.join(0)
                code = proc.exitcode
                del self.children[wid]
                self._seen.discard(wid)
                silent = wid in self._silent
                self._silent.discard(wid)
                self.store.forget_worker(wid)
                for jid in self.store.ids_in_state("running"):
                    job = self.store.get(jid)
                    if job is not None and job.get("owner") == wid:
                        reason = (
                            f"worker {wid} stopped sending heartbeats and was killed"
                            if silent
                            else f"worker process exited with code {code}"
                        )
                        done = recover_dead_job(self.store, job, reason, self.settings.max_attempts)
                        log.warning("job %s: %s -> %s", jid, reason, done and done["state"])
                if not self._halt.is_set():
                    self._spawn()
                    self.notify()
