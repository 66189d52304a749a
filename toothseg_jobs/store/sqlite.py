"""SQLite job store for the embedded mode (WAL, one connection per thread, multi-process safe)."""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from pathlib import Path
from typing import Any

from toothseg_jobs.store.base import (
    STATES,
    TERMINAL_STATES,
    Job,
    JobStore,
    QueueFull,
    histogram_increments,
    stats_from_fields,
)

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY,
    state TEXT NOT NULL,
    owner TEXT,
    expires_at REAL,
    doc TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS jobs_state ON jobs(state, id);
CREATE INDEX IF NOT EXISTS jobs_expiry ON jobs(expires_at);
CREATE TABLE IF NOT EXISTS idempotency (
    key TEXT PRIMARY KEY,
    payload_hash TEXT NOT NULL,
    job_id TEXT NOT NULL,
    expires_at REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS workers (
    id TEXT PRIMARY KEY,
    expires_at REAL NOT NULL,
    info TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS callbacks_due (
    job_id TEXT PRIMARY KEY,
    not_before REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS stage_stats (
    stage TEXT NOT NULL,
    field TEXT NOT NULL,
    value REAL NOT NULL,
    PRIMARY KEY (stage, field)
);
"""


class SQLiteJobStore(JobStore):
    """Jobs in one SQLite file; every write is its own ``BEGIN IMMEDIATE`` transaction."""

    kind = "sqlite"

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._local = threading.local()
        con = self._con()
        con.executescript(_SCHEMA)
        with self._tx() as tx:  # stores made before tenancy: add the principal column
            cols = {r[1] for r in tx.execute("PRAGMA table_info(jobs)")}
            if "principal" not in cols:
                tx.execute("ALTER TABLE jobs ADD COLUMN principal TEXT")
                tx.execute("UPDATE jobs SET principal = json_extract(doc, '$.principal')")
            tx.execute("CREATE INDEX IF NOT EXISTS jobs_principal ON jobs(principal, id)")
            tx.execute(
                "CREATE INDEX IF NOT EXISTS jobs_principal_state ON jobs(principal, state, id)"
            )

    # --- connection handling -------------------------------------------------------------------
    def _con(self) -> sqlite3.Connection:
        con = getattr(self._local, "con", None)
        if con is None:
            con = sqlite3.connect(self.path, timeout=30.0, isolation_level=None)
            con.execute("PRAGMA journal_mode=WAL")
            con.execute("PRAGMA synchronous=NORMAL")
            con.execute("PRAGMA busy_timeout=30000")
            self._local.con = con
        return con

    class _Tx:
        def __init__(self, con: sqlite3.Connection) -> None:
            self.con = con

        def __enter__(self) -> sqlite3.Connection:
            self.con.execute("BEGIN IMMEDIATE")
            return self.con

        def __exit__(self, exc_type: Any, *rest: Any) -> None:
            self.con.execute("ROLLBACK" if exc_type else "COMMIT")

    def _tx(self) -> SQLiteJobStore._Tx:
        return SQLiteJobStore._Tx(self._con())

    def close(self) -> None:
        con = getattr(self._local, "con", None)
        if con is not None:
            con.close()
            self._local.con = None

    # --- jobs ----------------------------------------------------------------------------------
    def create(self, job: Job, max_queued: int | None = None) -> None:
        with self._tx() as con:  # BEGIN IMMEDIATE: the count and the insert are one step
            if max_queued is not None and job["state"] == "queued":
                (queued,) = con.execute(
                    "SELECT COUNT(*) FROM jobs WHERE state = 'queued'"
                ).fetchone()
                if int(queued) >= max_queued:
                    raise QueueFull(int(queued))
            con.execute(
                "INSERT INTO jobs (id, state, owner, expires_at, principal, doc) VALUES "
                "(?, ?, ?, ?, ?, ?)",
                (
                    job["id"],
                    job["state"],
                    job.get("owner"),
                    job.get("expires_at"),
                    job.get("principal"),
                    json.dumps(job),
                ),
            )

    def get(self, job_id: str) -> Job | None:
        row = self._con().execute("SELECT doc FROM jobs WHERE id = ?", (job_id,)).fetchone()
        return None if row is None else json.loads(row[0])

    def update(
        self,
        job_id: str,
        fields: dict[str, Any],
        expect_states: tuple[str, ...] | None = None,
        expect_owner: str | None = None,
    ) -> Job | None:
        with self._tx() as con:
            row = con.execute("SELECT doc FROM jobs WHERE id = ?", (job_id,)).fetchone()
            if row is None:
                return None
            job = json.loads(row[0])
            if expect_states is not None and job["state"] not in expect_states:
                return None
            if expect_owner is not None and job.get("owner") != expect_owner:
                return None
            old_state = job["state"]
            job.update(fields)
            if (
                old_state not in TERMINAL_STATES
                and job["state"] in TERMINAL_STATES
                and job.get("callback_url")
            ):
                con.execute(
                    "INSERT OR IGNORE INTO callbacks_due (job_id, not_before) VALUES (?, 0)",
                    (job_id,),
                )
            con.execute(
                "UPDATE jobs SET state = ?, owner = ?, expires_at = ?, doc = ? WHERE id = ?",
                (job["state"], job.get("owner"), job.get("expires_at"), json.dumps(job), job_id),
            )
        if old_state not in TERMINAL_STATES and job["state"] in TERMINAL_STATES:
            self._notify_terminal(job_id)  # after COMMIT: a reader woken now sees the new state
        return job

    def claim_next(self, owner: str) -> Job | None:
        """Atomically take the oldest queued job (embedded pool)."""
        with self._tx() as con:
            row = con.execute(
                "SELECT id, doc FROM jobs WHERE state = 'queued' ORDER BY id LIMIT 1"
            ).fetchone()
            if row is None:
                return None
            job = json.loads(row[1])
            now = time.time()
            job.update(
                state="running",
                owner=owner,
                attempts=int(job.get("attempts", 0)) + 1,
                started_at=now,
                updated_at=now,
                stage="starting",
                progress=0.0,
            )
            con.execute(
                "UPDATE jobs SET state = 'running', owner = ?, doc = ? WHERE id = ?",
                (owner, json.dumps(job), row[0]),
            )
            return job

    def delete(self, job_id: str) -> bool:
        with self._tx() as con:
            cur = con.execute("DELETE FROM jobs WHERE id = ?", (job_id,))
            return cur.rowcount > 0

    def claim_due_callbacks(self, now: float, lease_s: float, limit: int = 16) -> list[str]:
        with self._tx() as con:
            rows = con.execute(
                "SELECT job_id FROM callbacks_due WHERE not_before <= ? ORDER BY job_id LIMIT ?",
                (now, limit),
            ).fetchall()
            ids = [str(r[0]) for r in rows]
            con.executemany(
                "UPDATE callbacks_due SET not_before = ? WHERE job_id = ?",
                [(now + lease_s, i) for i in ids],
            )
            return ids

    def callback_done(self, job_id: str) -> None:
        with self._tx() as con:
            con.execute("DELETE FROM callbacks_due WHERE job_id = ?", (job_id,))

    def page(
        self,
        limit: int,
        cursor: str | None = None,
        state: str | None = None,
        principal: str | None = None,
    ) -> tuple[list[Job], str | None]:
        q = "SELECT doc FROM jobs WHERE 1=1"
        args: list[Any] = []
        if principal is not None:
            q += " AND principal = ?"
            args.append(principal)
        if cursor:
            q += " AND id < ?"
            args.append(cursor)
        if state:
            q += " AND state = ?"
            args.append(state)
        q += " ORDER BY id DESC LIMIT ?"
        args.append(limit + 1)
        rows = self._con().execute(q, args).fetchall()
        jobs = [json.loads(r[0]) for r in rows[:limit]]
        nxt = jobs[-1]["id"] if len(rows) > limit and jobs else None
        return jobs, nxt

    def counts(self) -> dict[str, int]:
        out = dict.fromkeys(STATES, 0)
        for state, n in self._con().execute("SELECT state, COUNT(*) FROM jobs GROUP BY state"):
            out[state] = int(n)
        return out

    def ids_in_state(self, state: str) -> list[str]:
        rows = self._con().execute("SELECT id FROM jobs WHERE state = ? ORDER BY id", (state,))
        return [r[0] for r in rows]

    def expired(self, now: float) -> list[str]:
        rows = self._con().execute(
            "SELECT id FROM jobs WHERE expires_at IS NOT NULL AND expires_at < ? "
            "AND state IN ('succeeded', 'failed', 'canceled')",
            (now,),
        )
        return [r[0] for r in rows]

    # --- idempotency ---------------------------------------------------------------------------
    def idempotency_put(
        self, key: str, payload_hash: str, job_id: str, ttl_s: float
    ) -> tuple[str, str]:
        now = time.time()
        with self._tx() as con:
            con.execute("DELETE FROM idempotency WHERE key = ? AND expires_at < ?", (key, now))
            row = con.execute(
                "SELECT payload_hash, job_id FROM idempotency WHERE key = ?", (key,)
            ).fetchone()
            if row is not None:
                return str(row[0]), str(row[1])
            con.execute(
                "INSERT INTO idempotency (key, payload_hash, job_id, expires_at) VALUES "
                "(?, ?, ?, ?)",
                (key, payload_hash, job_id, now + ttl_s),
            )
            return payload_hash, job_id

    def idempotency_drop(self, key: str) -> None:
        with self._tx() as con:
            con.execute("DELETE FROM idempotency WHERE key = ?", (key,))

    # --- workers -------------------------------------------------------------------------------
    def heartbeat(self, worker_id: str, info: dict[str, Any], ttl_s: float) -> None:
        with self._tx() as con:
            con.execute(
                "INSERT INTO workers (id, expires_at, info) VALUES (?, ?, ?) "
                "ON CONFLICT(id) DO UPDATE SET expires_at = excluded.expires_at, info = "
                "excluded.info",
                (worker_id, time.time() + ttl_s, json.dumps(info)),
            )

    def workers(self) -> list[dict[str, Any]]:
        rows = (
            self._con()
            .execute("SELECT id, info FROM workers WHERE expires_at > ?", (time.time(),))
            .fetchall()
        )
        return [{"id": r[0], **json.loads(r[1])} for r in rows]

    def forget_worker(self, worker_id: str) -> None:
        with self._tx() as con:
            con.execute("DELETE FROM workers WHERE id = ?", (worker_id,))

    def forget_all_workers(self) -> None:
        """Embedded start-up: no worker of a previous process is alive."""
        with self._tx() as con:
            con.execute("DELETE FROM workers")

    # --- metrics -------------------------------------------------------------------------------
    def record_stage_timings(self, timings_ms: dict[str, float]) -> None:
        incs = histogram_increments(timings_ms)
        with self._tx() as con:
            con.executemany(
                "INSERT INTO stage_stats (stage, field, value) VALUES (?, ?, ?) "
                "ON CONFLICT(stage, field) DO UPDATE SET value = value + excluded.value",
                incs,
            )

    def stage_stats(self) -> dict[str, dict[str, Any]]:
        rows = self._con().execute("SELECT stage, field, value FROM stage_stats").fetchall()
        return stats_from_fields([(r[0], r[1], r[2]) for r in rows])

    def ping(self) -> None:
        self._con().execute("SELECT 1").fetchone()
