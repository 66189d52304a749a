"""Redis job store for the scale-out mode: no job state lives in API memory.

Keys (all under ``prefix``):

- ``job:<id>``            string, the job document (JSON)
- ``jobs``                sorted set of every id, all scores 0, ordered by id (= creation time)
- ``state:<state>``       sorted set of the ids in each state (lexicographic, oldest first)
- ``expiry``              sorted set id -> expires_at of finished jobs
- ``idem:<key>``          JSON ``[payload_hash, job_id]`` with a TTL
- ``worker:<id>``         JSON heartbeat info with a TTL; ``workers`` set of ids seen
- ``stagestats``          hash ``<stage>|<field>`` -> count / sum / cumulative bucket counts
- ``pjobs:<principal>``, ``pstate:<principal>:<state>``  the same sorted sets per API key (tenancy)
- ``callbacks:due``       sorted set id -> not-before time of the callbacks to deliver
- ``events:terminal``     pub/sub channel: the id of each job entering a terminal state,
  published in the transition's ``MULTI`` (``Prefer: wait``)

State transitions are optimistic transactions (``WATCH`` / ``MULTI``) on ``job:<id>``.
Admission (count the queue, insert) and claiming due callbacks are Lua scripts, each one
atomic step on the server.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import redis

from toothseg_jobs.store.base import (
    STATES,
    TERMINAL_STATES,
    Job,
    JobStore,
    QueueFull,
    TerminalListener,
    histogram_increments,
    stats_from_fields,
)

_log = logging.getLogger("toothseg.service.store")

# KEYS: job, jobs, state:<s>, state:queued, pjobs:<p> | "", pstate:<p>:<s> | ""
# ARGV: doc, id, max_queued (-1 = no limit)   ->   {1, 0} created | {0, n} full | {-1, 0} exists
_CREATE_LUA = """
local maxq = tonumber(ARGV[3])
if maxq >= 0 then
  local q = redis.call('ZCARD', KEYS[4])
  if q >= maxq then return {0, q} end
end
if not redis.call('SET', KEYS[1], ARGV[1], 'NX') then return {-1, 0} end
redis.call('ZADD', KEYS[2], 0, ARGV[2])
redis.call('ZADD', KEYS[3], 0, ARGV[2])
if KEYS[5] ~= '' then
  redis.call('ZADD', KEYS[5], 0, ARGV[2])
  redis.call('ZADD', KEYS[6], 0, ARGV[2])
end
return {1, 0}
"""

# KEYS: callbacks:due   ARGV: now, now + lease, limit   ->   the ids claimed
_CLAIM_DUE_LUA = """
local ids = redis.call('ZRANGEBYSCORE', KEYS[1], '-inf', ARGV[1], 'LIMIT', 0, tonumber(ARGV[3]))
for _, id in ipairs(ids) do redis.call('ZADD', KEYS[1], ARGV[2], id) end
return ids
"""


class RedisJobStore(JobStore):
    kind = "redis"

    def __init__(self, url: str, prefix: str = "toothseg:") -> None:
        self.url = url
        self.prefix = prefix
        self.r = redis.Redis.from_url(
            url,
            decode_responses=True,
            socket_timeout=5.0,
            socket_connect_timeout=3.0,
            health_check_interval=30,
        )

        self._create = self.r.register_script(_CREATE_LUA)
        self._claim_due = self.r.register_script(_CLAIM_DUE_LUA)

    def _k(self, *parts: str) -> str:
        return self.prefix + ":".join(parts)

    # --- jobs ----------------------------------------------------------------------------------
    def create(self, job: Job, max_queued: int | None = None) -> None:
        jid, state, principal = job["id"], job["state"], job.get("principal")
        limit = max_queued if max_queued is not None and state == "queued" else -1
        keys = [
            self._k("job", jid),
            self._k("jobs"),
            self._k("state", state),
            self._k("state", "queued"),
            self._k("pjobs", principal) if principal else "",
            self._k("pstate", principal, state) if principal else "",
        ]
        status, queued = self._create(keys=keys, args=[json.dumps(job), jid, limit])
        if int(status) == 0:
            raise QueueFull(int(queued))
        if int(status) < 0:
            raise ValueError(f"job {jid} exists")

    def get(self, job_id: str) -> Job | None:
        raw = self.r.get(self._k("job", job_id))
        return None if raw is None else json.loads(raw)

    def update(
        self,
        job_id: str,
        fields: dict[str, Any],
        expect_states: tuple[str, ...] | None = None,
        expect_owner: str | None = None,
    ) -> Job | None:
        key = self._k("job", job_id)
        with self.r.pipeline() as pipe:
            while True:
                try:
                    pipe.watch(key)
                    raw = pipe.get(key)
                    if raw is None:
                        pipe.unwatch()
                        return None
                    job = json.loads(raw)
                    if expect_states is not None and job["state"] not in expect_states:
                        pipe.unwatch()
                        return None
                    if expect_owner is not None and job.get("owner") != expect_owner:
                        pipe.unwatch()
                        return None
                    old_state = job["state"]
                    job.update(fields)
                    principal = job.get("principal")
                    pipe.multi()
                    pipe.set(key, json.dumps(job))
                    if job["state"] != old_state:
                        pipe.zrem(self._k("state", old_state), job_id)
                        pipe.zadd(self._k("state", job["state"]), {job_id: 0})
                        if principal:
                            pipe.zrem(self._k("pstate", principal, old_state), job_id)
                            pipe.zadd(self._k("pstate", principal, job["state"]), {job_id: 0})
                        if (
                            old_state not in TERMINAL_STATES
                            and job["state"] in TERMINAL_STATES
                            and job.get("callback_url")
                        ):
                            pipe.zadd(self._k("callbacks", "due"), {job_id: 0}, nx=True)
                    terminal = old_state not in TERMINAL_STATES and job["state"] in TERMINAL_STATES
                    if terminal:  # for every API process waiting on it (Prefer: wait)
                        pipe.publish(self._k("events", "terminal"), job_id)
                    if job.get("expires_at") is not None:
                        pipe.zadd(self._k("expiry"), {job_id: float(job["expires_at"])})
                    pipe.execute()
                    if terminal:
                        self._notify_terminal(job_id)
                    return job
                except redis.WatchError:
                    continue

    notifies_other_processes = True

    def watch_terminal(self, listener: TerminalListener) -> Callable[[], None]:
        """Subscribe to the ``events:terminal`` channel every :meth:`update` publishes to, in a
        daemon thread that reconnects after errors; ``listener`` sees the terminal transitions
        of every process (workers, other API replicas, this one).  Returns the stop function."""
        stop = threading.Event()
        channel = self._k("events", "terminal")

        def run() -> None:
            while not stop.is_set():
                pubsub = None
                try:
                    pubsub = self.r.pubsub(ignore_subscribe_messages=True)
                    pubsub.subscribe(channel)
                    while not stop.is_set():
                        msg = pubsub.get_message(timeout=1.0)
                        if msg is not None and msg.get("type") == "message":
                            listener(str(msg["data"]))
                except Exception:
                    _log.warning("job-event subscription lost; reconnecting", exc_info=True)
                    stop.wait(1.0)
                finally:
                    if pubsub is not None:
                        try:
                            pubsub.close()
                        except Exception:
                            pass

        thread = threading.Thread(target=run, name="job-events", daemon=True)
        thread.start()

        def halt() -> None:
            stop.set()
            thread.join(3.0)

        return halt

    def delete(self, job_id: str) -> bool:
        job = self.get(job_id)
        principal = (job or {}).get("principal")
        pipe = self.r.pipeline()
        pipe.delete(self._k("job", job_id))
        pipe.zrem(self._k("jobs"), job_id)
        for s in STATES:
            pipe.zrem(self._k("state", s), job_id)
            if principal:
                pipe.zrem(self._k("pstate", principal, s), job_id)
        if principal:
            pipe.zrem(self._k("pjobs", principal), job_id)
        pipe.zrem(self._k("expiry"), job_id)
        pipe.execute()
        return job is not None

    def claim_due_callbacks(self, now: float, lease_s: float, limit: int = 16) -> list[str]:
        ids = self._claim_due(keys=[self._k("callbacks", "due")], args=[now, now + lease_s, limit])
        return [str(i) for i in ids]

    def callback_done(self, job_id: str) -> None:
        self.r.zrem(self._k("callbacks", "due"), job_id)

    def page(
        self,
        limit: int,
        cursor: str | None = None,
        state: str | None = None,
        principal: str | None = None,
    ) -> tuple[list[Job], str | None]:
        if principal is not None:
            zkey = self._k("pstate", principal, state) if state else self._k("pjobs", principal)
        else:
            zkey = self._k("state", state) if state else self._k("jobs")
        hi = f"({cursor}" if cursor else "+"
        ids = [str(i) for i in self.r.zrevrangebylex(zkey, hi, "-", start=0, num=limit + 1)]
        page = ids[:limit]
        docs = self.r.mget([self._k("job", i) for i in page]) if page else []
        jobs = [json.loads(d) for d in docs if d is not None]
        nxt = page[-1] if len(ids) > limit and page else None
        return jobs, nxt

    def counts(self) -> dict[str, int]:
        pipe = self.r.pipeline()
        for s in STATES:
            pipe.zcard(self._k("state", s))
        return {s: int(n) for s, n in zip(STATES, pipe.execute(), strict=True)}

    def ids_in_state(self, state: str) -> list[str]:
        return [str(i) for i in self.r.zrangebylex(self._k("state", state), "-", "+")]

    def expired(self, now: float) -> list[str]:
        return [str(i) for i in self.r.zrangebyscore(self._k("expiry"), "-inf", f"({now}")]

    # --- idempotency ---------------------------------------------------------------------------
    def idempotency_put(
        self, key: str, payload_hash: str, job_id: str, ttl_s: float
    ) -> tuple[str, str]:
        k = self._k("idem", key)
        if self.r.set(k, json.dumps([payload_hash, job_id]), nx=True, px=int(ttl_s * 1000)):
            return payload_hash, job_id
        raw = self.r.get(k)
        if raw is None:  # expired in between: try once more
            self.r.set(k, json.dumps([payload_hash, job_id]), nx=True, px=int(ttl_s * 1000))
            return payload_hash, job_id
        h, j = json.loads(raw)
        return str(h), str(j)

    def idempotency_drop(self, key: str) -> None:
        self.r.delete(self._k("idem", key))

    # --- workers -------------------------------------------------------------------------------
    def heartbeat(self, worker_id: str, info: dict[str, Any], ttl_s: float) -> None:
        pipe = self.r.pipeline()
        pipe.set(self._k("worker", worker_id), json.dumps(info), px=int(ttl_s * 1000))
        pipe.sadd(self._k("workers"), worker_id)
        pipe.execute()

    def workers(self) -> list[dict[str, Any]]:
        ids = sorted(str(i) for i in self.r.smembers(self._k("workers")))
        if not ids:
            return []
        docs = self.r.mget([self._k("worker", i) for i in ids])
        out, gone = [], []
        for wid, d in zip(ids, docs, strict=True):
            if d is None:
                gone.append(wid)
            else:
                out.append({"id": wid, **json.loads(d)})
        if gone:
            self.r.srem(self._k("workers"), *gone)
        return out

    def forget_worker(self, worker_id: str) -> None:
        pipe = self.r.pipeline()
        pipe.delete(self._k("worker", worker_id))
        pipe.srem(self._k("workers"), worker_id)
        pipe.execute()

    # --- metrics -------------------------------------------------------------------------------
    def record_stage_timings(self, timings_ms: dict[str, float]) -> None:
        pipe = self.r.pipeline()
        for stage, fld, inc in histogram_increments(timings_ms):
            if fld == "sum":
                pipe.hincrbyfloat(self._k("stagestats"), f"{stage}|{fld}", inc)
            else:
                pipe.hincrby(self._k("stagestats"), f"{stage}|{fld}", int(inc))
        pipe.execute()

    def stage_stats(self) -> dict[str, dict[str, Any]]:
        raw = self.r.hgetall(self._k("stagestats"))
        rows = []
        for k, v in raw.items():
            stage, _, fld = str(k).partition("|")
            rows.append((stage, fld, float(v)))
        return stats_from_fields(rows)

    def ping(self) -> None:
        self.r.ping()

    def close(self) -> None:
        self.r.close()

    def wipe(self) -> int:
        """Delete every key under the prefix (tests)."""
        n = 0
        for k in self.r.scan_iter(match=self.prefix + "*", count=500):
            n += int(self.r.delete(k))
        return n

    def now(self) -> float:
        return time.time()
