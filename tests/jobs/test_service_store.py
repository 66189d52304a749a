"""The JobStore contract, run against both implementations (SQLite file, real Redis)."""

from __future__ import annotations

import threading
import time
import uuid

import pytest

from toothseg_jobs.store import STATES, JobStore, new_job_id, open_store


@pytest.fixture(params=["sqlite", "redis"])
def store(request: pytest.FixtureRequest, tmp_path) -> JobStore:
    if request.param == "sqlite":
        s = open_store(f"sqlite:///{tmp_path}/jobs.sqlite3")
        yield s
        s.close()
        return
    import redis

    try:
        redis.Redis(host="127.0.0.1", port=6379, socket_connect_timeout=1).ping()
    except redis.RedisError:
        pytest.skip("no Redis on 127.0.0.1:6379")
    s = open_store("redis://127.0.0.1:6379/13", prefix=f"tsunit-{uuid.uuid4().hex[:8]}:")
    yield s
    s.wipe()  # type: ignore[attr-defined]
    s.close()


def _job(**kw) -> dict:
    now = time.time()
    return {
        "id": new_job_id(),
        "state": "queued",
        "created_at": now,
        "owner": None,
        "attempts": 0,
        **kw,
    }


def test_ids_sort_by_creation() -> None:
    ids = [new_job_id() for _ in range(50)]
    assert ids == sorted(ids) and len(set(ids)) == 50
    assert all(len(i) == 24 and i.isalnum() for i in ids)


def test_transitions_are_compare_and_set(store: JobStore) -> None:
    j = _job()
    store.create(j)
    assert store.get(j["id"])["state"] == "queued"
    claimed = store.claim(j["id"], "w1")
    assert claimed["state"] == "running" and claimed["owner"] == "w1" and claimed["attempts"] == 1
    assert store.claim(j["id"], "w2") is None  # already running
    # the wrong owner cannot finish it; the right one can
    assert store.update(j["id"], {"state": "succeeded"}, ("running",), expect_owner="w2") is None
    done = store.update(
        j["id"], {"state": "succeeded", "expires_at": time.time() - 1}, ("running",), "w1"
    )
    assert done["state"] == "succeeded"
    assert store.update(j["id"], {"state": "canceled"}, ("queued",)) is None
    assert store.get(j["id"])["state"] == "succeeded"
    assert store.update("0" * 24, {"state": "failed"}) is None
    counts = store.counts()
    assert set(counts) == set(STATES) and counts["succeeded"] == 1 and counts["queued"] == 0
    assert store.expired(time.time()) == [j["id"]]
    assert (
        store.delete(j["id"]) is True
        and store.get(j["id"]) is None
        and store.delete(j["id"]) is False
    )
    assert store.counts()["succeeded"] == 0


def test_concurrent_claims_give_each_job_once(store: JobStore) -> None:
    jobs = [_job() for _ in range(10)]
    for j in jobs:
        store.create(j)
    won: list[tuple[str, str]] = []
    lock = threading.Lock()

    def worker(name: str) -> None:
        for j in jobs:
            if store.claim(j["id"], name) is not None:
                with lock:
                    won.append((j["id"], name))

    threads = [threading.Thread(target=worker, args=(f"w{i}",)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(jid for jid, _ in won) == sorted(j["id"] for j in jobs)


def test_cursor_pagination_and_state_filter(store: JobStore) -> None:
    jobs = [_job() for _ in range(7)]
    for j in jobs:
        store.create(j)
    store.claim(jobs[3]["id"], "w")
    seen, cursor = [], None
    while True:
        page, cursor = store.page(3, cursor)
        seen += [j["id"] for j in page]
        if cursor is None:
            break
    assert seen == [j["id"] for j in reversed(jobs)]
    running, nxt = store.page(10, None, "running")
    assert [j["id"] for j in running] == [jobs[3]["id"]] and nxt is None
    assert store.ids_in_state("queued") == [j["id"] for j in jobs if j is not jobs[3]]


def test_idempotency_and_workers_and_stats(store: JobStore) -> None:
    assert store.idempotency_put("k", "h1", "job1", 60) == ("h1", "job1")
    assert store.idempotency_put("k", "h2", "job2", 60) == ("h1", "job1")
    store.idempotency_drop("k")
    assert store.idempotency_put("k", "h2", "job2", 60) == ("h2", "job2")
    store.heartbeat("w1", {"model_loaded": True}, 0.3)
    store.heartbeat("w2", {"model_loaded": False}, 60)
    assert {w["id"] for w in store.workers()} == {"w1", "w2"}
    time.sleep(0.5)
    assert [w["id"] for w in store.workers()] == ["w2"]
    j = _job()
    store.create(j)
    store.claim(j["id"], "w1")  # w1's heartbeat expired: its running job is orphaned
    assert [x["id"] for x in store.dead_owner_jobs()] == [j["id"]]
    store.record_stage_timings({"load": 20.0, "refine": 700.0, "total": 720.0})
    store.record_stage_timings({"load": 40.0})
    st = store.stage_stats()
    assert "total" not in st
    assert st["load"]["count"] == 2 and st["load"]["sum"] == pytest.approx(0.06)
    assert st["load"]["buckets"]["0.05"] == 2 and st["load"]["buckets"]["0.01"] == 0
    assert st["refine"]["buckets"]["0.5"] == 0 and st["refine"]["buckets"]["1.0"] == 1
    assert st["refine"]["buckets"]["+Inf"] == 1


def test_queue_admission_is_atomic(store: JobStore) -> None:
    """Item 6: 20 concurrent creates against a limit of 5 admit exactly 5 (one atomic step)."""
    from toothseg_jobs.store import QueueFull

    admitted, refused = [], []
    lock = threading.Lock()
    barrier = threading.Barrier(20)

    def submit() -> None:
        j = _job()
        barrier.wait()
        try:
            store.create(j, max_queued=5)
        except QueueFull as full:
            with lock:
                refused.append(full.queued)
        else:
            with lock:
                admitted.append(j["id"])

    threads = [threading.Thread(target=submit) for _ in range(20)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(admitted) == 5 and len(refused) == 15
    assert all(q == 5 for q in refused)
    assert store.counts()["queued"] == 5
    # a claimed job frees a place; jobs that are not queued are never refused
    store.claim(admitted[0], "w")
    store.create(_job(), max_queued=5)
    with pytest.raises(QueueFull):
        store.create(_job(), max_queued=5)
    store.create(_job(state="succeeded"), max_queued=5)
    assert store.counts()["queued"] == 5 and store.counts()["succeeded"] == 1


def test_pages_per_principal(store: JobStore) -> None:
    """Item 5: a tenant's page holds its jobs only, with and without a state filter."""
    a = [_job(principal="aaaa") for _ in range(4)]
    b = [_job(principal="bbbb") for _ in range(3)]
    for j in a + b:
        store.create(j)
    store.claim(a[1]["id"], "w")
    store.update(a[1]["id"], {"state": "succeeded"}, ("running",))
    seen, cursor = [], None
    while True:
        page, cursor = store.page(2, cursor, principal="aaaa")
        seen += [j["id"] for j in page]
        if cursor is None:
            break
    assert seen == [j["id"] for j in reversed(a)]
    assert [j["id"] for j in store.page(10, None, "succeeded", principal="aaaa")[0]] == [a[1]["id"]]
    assert store.page(10, None, "succeeded", principal="bbbb")[0] == []
    assert [j["id"] for j in store.page(10, principal="bbbb")[0]] == [j["id"] for j in reversed(b)]
    assert len(store.page(100)[0]) == 7  # no principal: every job (admin)
    store.delete(a[0]["id"])
    assert a[0]["id"] not in [j["id"] for j in store.page(10, principal="aaaa")[0]]


def test_every_terminal_transition_makes_one_callback_due(store: JobStore) -> None:
    """Item 7: whatever moves a job with a callback_url into a terminal state (runner, cancel,
    reaper, time limit) puts it on the due list once, atomically with the transition."""
    cb = {
        "callback_url": "http://127.0.0.1:9/x",
        "callback": {"url": "http://127.0.0.1:9/x", "state": "pending"},
    }
    canceled, failed, succeeded, plain = _job(**cb), _job(**cb), _job(**cb), _job()
    for j in (canceled, failed, succeeded, plain):
        store.create(j)
    now = time.time()
    assert store.claim_due_callbacks(now, 60) == []
    store.update(canceled["id"], {"state": "canceled"}, ("queued",))  # canceled while queued
    store.claim(failed["id"], "w")
    store.update(failed["id"], {"state": "failed"}, ("running",), "w")  # reaper / time limit
    store.claim(succeeded["id"], "w")
    store.claim(plain["id"], "w")
    store.update(
        plain["id"], {"state": "succeeded"}, ("running",), "w"
    )  # no callback_url: nothing due
    due = store.claim_due_callbacks(now, 60)
    assert sorted(due) == sorted([canceled["id"], failed["id"]])
    assert store.claim_due_callbacks(now, 60) == []  # claimed: nobody else gets them
    store.update(succeeded["id"], {"state": "succeeded"}, ("running",), "w")
    store.update(
        succeeded["id"], {"progress": 1.0}
    )  # a later update of a finished job: not due again
    assert store.claim_due_callbacks(now, 60) == [succeeded["id"]]
    store.callback_done(canceled["id"])
    store.callback_done(succeeded["id"])
    # the lease of the one not marked done runs out: it is due again (its deliverer died)
    assert store.claim_due_callbacks(now + 61, 60) == [failed["id"]]
    store.callback_done(failed["id"])
    assert store.claim_due_callbacks(now + 1000, 60) == []
