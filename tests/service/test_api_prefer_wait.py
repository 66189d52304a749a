"""``Prefer: wait=N`` (RFC 7240) on ``POST /v1/jobs`` and ``GET /v1/jobs/{id}``, against real
servers: the answer comes when the job is terminal (woken by the store's notification, not
by the safety re-read), or after N seconds with the current state; a wait holds no thread."""

from __future__ import annotations

import concurrent.futures as cf
import threading
import time
from datetime import datetime
from pathlib import Path

import httpx
import pytest

from toothseg_service.testing import ServerProcess, model_for_tests, upload, write_scan
from toothseg_service.waiting import MAX_WAIT_S, preferred_wait

#: the safety re-read of a waiting request, set far above every wait below: an answer that
#: comes sooner than this was woken by the store's notification
RECHECK_S = 40


def _ts(iso: str) -> float:
    return datetime.fromisoformat(iso.replace("Z", "+00:00")).timestamp()


@pytest.fixture(scope="module")
def scan(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_scan(tmp_path_factory.mktemp("scans") / "jaw.ply", n_faces=6000, seed=4)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory):
    """One worker: jobs run."""
    d = tmp_path_factory.mktemp("wait")
    srv = ServerProcess(
        {
            "TOOTHSEG_DATA_DIR": d / "data",
            "TOOTHSEG_MODEL_PATH": model_for_tests(d),
            "TOOTHSEG_WORKERS": 1,
            "TOOTHSEG_WAIT_RECHECK_S": RECHECK_S,
        },
        d / "server.log",
    )
    srv.start()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def idle_server(tmp_path_factory: pytest.TempPathFactory):
    """No worker: jobs stay queued until canceled."""
    d = tmp_path_factory.mktemp("wait-idle")
    srv = ServerProcess(
        {
            "TOOTHSEG_DATA_DIR": d / "data",
            "TOOTHSEG_MODEL_PATH": model_for_tests(d),
            "TOOTHSEG_WORKERS": 0,
            "TOOTHSEG_WAIT_RECHECK_S": RECHECK_S,
            "TOOTHSEG_MAX_QUEUE_DEPTH": 500,
        },
        d / "server.log",
    )
    srv.start(wait_ready=False)
    yield srv
    srv.stop()


def test_preferred_wait_parses_rfc7240() -> None:
    assert preferred_wait(["wait=10"]) == 10
    assert preferred_wait(["respond-async, wait=5"]) == 5
    assert preferred_wait(["handling=lenient", "Wait = 7"]) == 7
    assert preferred_wait(['wait="3"']) == 3
    assert preferred_wait(["wait=600"]) == MAX_WAIT_S == 60
    assert preferred_wait(["wait=abc"]) is None
    assert preferred_wait(["wait=-1"]) is None
    assert preferred_wait(["respond-async"]) is None
    assert preferred_wait([]) is None


def test_post_with_wait_answers_201_once_succeeded(server: ServerProcess, scan: Path) -> None:
    with httpx.Client(base_url=server.url, timeout=90) as c:
        t0 = time.perf_counter()
        r = upload(c, scan, jaw="lower", headers={"Prefer": "wait=30"})
        elapsed = time.perf_counter() - t0
        received = time.time()
        assert r.status_code == 201, r.text
        assert r.headers["preference-applied"] == "wait=30"
        job = r.json()
        assert job["state"] == "succeeded", job
        assert r.headers["location"] == f"/v1/jobs/{job['id']}"
        assert "retry-after" not in r.headers
        assert elapsed < 30
        # woken by the notification: the safety re-read is 40 s away, the answer came within
        # seconds of the worker's terminal transition
        assert received - _ts(job["finished_at"]) < 5.0, (received, job["finished_at"])
        res = c.get(f"/v1/jobs/{job['id']}/result", params={"format": "json"})
        assert res.status_code == 200 and len(res.json()["labels"]) == job["input"]["n_vertices"]


def test_get_with_wait_answers_when_terminal(server: ServerProcess, scan: Path) -> None:
    with httpx.Client(base_url=server.url, timeout=90) as c:
        r = upload(c, scan)
        assert r.status_code == 202 and "preference-applied" not in r.headers
        jid = r.json()["id"]
        sent = time.time()
        r = c.get(f"/v1/jobs/{jid}", headers={"Prefer": "respond-async, wait=30"})
        received = time.time()
        assert r.status_code == 200
        assert r.headers["preference-applied"] == "wait=30"
        assert "Prefer" in r.headers["vary"]
        job = r.json()
        assert job["state"] == "succeeded"
        assert _ts(job["finished_at"]) > sent  # the request was waiting when the job finished
        assert received - _ts(job["finished_at"]) < 5.0
        # a finished job answers at once, whatever the wait (and the wait is capped at 60)
        t0 = time.perf_counter()
        r = c.get(f"/v1/jobs/{jid}", headers={"Prefer": "wait=600"})
        assert r.headers["preference-applied"] == "wait=60" and r.json()["state"] == "succeeded"
        assert time.perf_counter() - t0 < 5.0
        # an invalid preference is ignored (RFC 7240), not an error
        r = c.get(f"/v1/jobs/{jid}", headers={"Prefer": "wait=soon"})
        assert r.status_code == 200 and "preference-applied" not in r.headers


def test_wait_times_out_with_the_current_state(idle_server: ServerProcess, scan: Path) -> None:
    with httpx.Client(base_url=idle_server.url, timeout=30) as c:
        t0 = time.perf_counter()
        r = upload(c, scan, headers={"Prefer": "wait=2"})
        elapsed = time.perf_counter() - t0
        assert r.status_code == 202, r.text  # not terminal: still 202, with the usual headers
        assert r.headers["preference-applied"] == "wait=2"
        assert r.json()["state"] == "queued" and int(r.headers["retry-after"]) >= 1
        assert 1.9 <= elapsed < 10, elapsed
        jid = r.json()["id"]
        t0 = time.perf_counter()
        r = c.get(f"/v1/jobs/{jid}", headers={"Prefer": "wait=1"})
        elapsed = time.perf_counter() - t0
        assert r.status_code == 200 and r.json()["state"] == "queued"
        assert r.headers["preference-applied"] == "wait=1" and int(r.headers["retry-after"]) >= 1
        assert 0.9 <= elapsed < 8, elapsed
        assert c.delete(f"/v1/jobs/{jid}").status_code == 200


def test_cancel_wakes_a_waiting_request(idle_server: ServerProcess, scan: Path) -> None:
    with httpx.Client(base_url=idle_server.url, timeout=60) as c:
        jid = upload(c, scan).json()["id"]
        out: dict[str, object] = {}

        def waiter() -> None:
            with httpx.Client(base_url=idle_server.url, timeout=60) as w:
                t0 = time.perf_counter()
                r = w.get(f"/v1/jobs/{jid}", headers={"Prefer": "wait=30"})
                out["elapsed"] = time.perf_counter() - t0
                out["response"] = r

        t = threading.Thread(target=waiter)
        t.start()
        time.sleep(1.0)
        assert "response" not in out  # still waiting on the queued job
        assert c.delete(f"/v1/jobs/{jid}").status_code == 200
        t.join(30)
        r = out["response"]
        assert isinstance(r, httpx.Response) and r.status_code == 200
        assert r.json()["state"] == "canceled"
        assert float(out["elapsed"]) < 10.0, out  # woken by the cancel, not after 30 s or 40 s


def test_waiting_requests_hold_no_thread(idle_server: ServerProcess, scan: Path) -> None:
    """60 requests wait at once (more than the 40 threads of the server's thread pool), and
    other requests are still answered at once."""
    with httpx.Client(base_url=idle_server.url, timeout=60) as c:
        jid = upload(c, scan).json()["id"]
        n = 60

        def wait_one(_: int) -> tuple[int, str, float]:
            with httpx.Client(base_url=idle_server.url, timeout=60) as w:
                t0 = time.perf_counter()
                r = w.get(f"/v1/jobs/{jid}", headers={"Prefer": "wait=8"})
                return r.status_code, r.json()["state"], time.perf_counter() - t0

        with cf.ThreadPoolExecutor(n) as pool:
            futures = [pool.submit(wait_one, i) for i in range(n)]
            time.sleep(2.0)
            assert not any(f.done() for f in futures)
            t0 = time.perf_counter()
            r = c.get(f"/v1/jobs/{jid}")  # no Prefer: answers now
            quick = time.perf_counter() - t0
            assert r.status_code == 200 and r.json()["state"] == "queued"
            assert c.get("/livez").status_code == 200
            # a request queued behind the waits would take the ~6 s they still have to run;
            # 4 s leaves room for a loaded machine and still tells the two apart
            assert quick < 4.0, quick
            results = [f.result(30) for f in futures]
        assert all(s == 200 and st == "queued" for s, st, _ in results)
        assert all(7.5 <= e < 20 for _, _, e in results), sorted(e for _, _, e in results)[:3]
        assert c.delete(f"/v1/jobs/{jid}").status_code == 200


def test_wait_on_an_unknown_job_is_404(idle_server: ServerProcess) -> None:
    with httpx.Client(base_url=idle_server.url, timeout=30) as c:
        r = c.get("/v1/jobs/0123456789abcdef01234567", headers={"Prefer": "wait=5"})
        assert r.status_code == 404
        assert r.headers["content-type"].startswith("application/problem+json")
        assert r.json()["type"].endswith("/job-not-found")


@pytest.mark.redis
def test_scale_out_wait_is_woken_by_a_celery_worker_through_redis(
    tmp_path: Path, scan: Path
) -> None:
    """Two API replicas on one Redis and one Celery worker: a job submitted to replica A and
    waited on at replica B is answered as soon as the worker finishes it (the Redis store's
    pub/sub notification reaches every API process; the safety re-read is 40 s away)."""
    import signal
    import uuid

    from services import redis_or_skip

    from toothseg_service.testing import CeleryWorkerProcess

    db = 11
    r = redis_or_skip(db)
    prefix = f"tswait-{uuid.uuid4().hex[:8]}:"
    env = {
        "TOOTHSEG_BROKER_URL": f"redis://127.0.0.1:6379/{db}",
        "TOOTHSEG_REDIS_PREFIX": prefix,
        "TOOTHSEG_DATA_DIR": tmp_path / "data",
        "TOOTHSEG_MODEL_PATH": model_for_tests(tmp_path),
        "TOOTHSEG_WAIT_RECHECK_S": RECHECK_S,
    }
    api_a = ServerProcess(env, tmp_path / "api-a.log").start(wait_ready=False)
    api_b = ServerProcess(env, tmp_path / "api-b.log").start(wait_ready=False)
    worker = CeleryWorkerProcess(
        env, tmp_path / "worker.log", name=f"w-{uuid.uuid4().hex[:6]}"
    ).start()
    try:
        api_a.wait("/readyz", timeout_s=90)
        with (
            httpx.Client(base_url=api_a.url, timeout=90) as a,
            httpx.Client(base_url=api_b.url, timeout=90) as b,
        ):
            resp = upload(a, scan, headers={"Prefer": "wait=45"})
            assert resp.status_code == 201, resp.text
            assert resp.json()["state"] == "succeeded"
            assert time.time() - _ts(resp.json()["finished_at"]) < 5.0
            jid = upload(a, scan).json()["id"]
            sent = time.time()
            resp = b.get(f"/v1/jobs/{jid}", headers={"Prefer": "wait=45"})
            received = time.time()
            assert resp.status_code == 200 and resp.headers["preference-applied"] == "wait=45"
            assert resp.json()["state"] == "succeeded", resp.json()
            assert _ts(resp.json()["finished_at"]) > sent  # B was waiting when the worker finished
            assert received - _ts(resp.json()["finished_at"]) < 5.0
    finally:
        worker.kill(signal.SIGKILL)
        api_a.stop()
        api_b.stop()
        for k in r.scan_iter(match=prefix + "*", count=500):
            r.delete(k)
        r.close()


def test_mesh_routes_wait_too(server: ServerProcess, scan: Path) -> None:
    with httpx.Client(base_url=server.url, timeout=90) as c, open(scan, "rb") as fh:
        r = c.post(
            "/v1/meshes",
            files={"file": (scan.name, fh, "application/octet-stream")},
            headers={"Prefer": "wait=45"},
        )
        assert r.status_code == 201, r.text
        assert r.headers["preference-applied"] == "wait=45"
        mesh = r.json()
        assert mesh["kind"] == "mesh" and mesh["state"] == "succeeded"
        assert r.headers["location"] == f"/v1/meshes/{mesh['id']}"
        r = c.get(f"/v1/meshes/{mesh['id']}", headers={"Prefer": "wait=45"})
        assert r.status_code == 200 and r.json()["state"] == "succeeded"
        assert r.headers["preference-applied"] == "wait=45"


def test_shutdown_answers_waiting_requests_at_once(tmp_path: Path, scan: Path) -> None:
    """SIGTERM while a request waits 30 s on a queued job: it is answered with the job's
    current state before the server exits, not cut off."""
    srv = ServerProcess(
        {
            "TOOTHSEG_DATA_DIR": tmp_path / "data",
            "TOOTHSEG_WORKERS": 0,
            "TOOTHSEG_WAIT_RECHECK_S": RECHECK_S,
        },
        tmp_path / "server.log",
    )
    srv.start(wait_ready=False)
    try:
        with httpx.Client(base_url=srv.url, timeout=60) as c:
            jid = upload(c, scan).json()["id"]
        with cf.ThreadPoolExecutor(1) as pool:

            def wait() -> tuple[httpx.Response, float]:
                with httpx.Client(base_url=srv.url, timeout=60) as w:
                    t0 = time.perf_counter()
                    return w.get(
                        f"/v1/jobs/{jid}", headers={"Prefer": "wait=30"}
                    ), time.perf_counter() - t0

            fut = pool.submit(wait)
            time.sleep(1.5)
            assert not fut.done()
            t0 = time.perf_counter()
            srv.stop()  # SIGTERM
            stopped = time.perf_counter() - t0
            r, elapsed = fut.result(30)
        assert r.status_code == 200 and r.json()["state"] == "queued"
        assert r.headers["preference-applied"] == "wait=30"
        assert elapsed < 10 and stopped < 10, (
            elapsed,
            stopped,
        )  # not the 30 s wait, nor the 10 s grace
    finally:
        srv.stop()
