"""Retention: delete finished jobs (records and files) once their TTL has passed."""

from __future__ import annotations

import logging
import threading
import time

from toothseg_jobs.storage import Storage
from toothseg_jobs.store import JobStore

log = logging.getLogger("toothseg.service.sweeper")


def sweep_once(store: JobStore, storage: Storage, now: float | None = None) -> list[str]:
    """Delete every expired job; returns their ids."""
    now = time.time() if now is None else now
    gone = []
    for jid in store.expired(now):
        job = store.get(jid)
        if job is None or job.get("state") not in ("succeeded", "failed", "canceled"):
            continue
        if job.get("expires_at") is None or float(job["expires_at"]) >= now:
            continue
        storage.delete_job_files(jid)
        store.delete(jid)
        gone.append(jid)
    storage.sweep_tmp(older_than_s=3600.0, now=now)
    if gone:
        log.info("sweeper deleted %d expired job(s)", len(gone))
    return gone


class Sweeper:
    def __init__(self, store: JobStore, storage: Storage, interval_s: float) -> None:
        self.store, self.storage, self.interval_s = store, storage, interval_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sweeper", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            try:
                sweep_once(self.store, self.storage)
            except Exception:
                log.exception("sweep failed")
