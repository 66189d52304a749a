"""Embedded mode lifecycle over real HTTP: auth, readiness, backpressure, cancel of a queued
job, retention (TTL + sweeper), and restarts that lose no job (queued and running)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import time
from pathlib import Path

import httpx
import pytest

from toothseg_jobs.callbacks import verify
from toothseg_jobs.settings import hash_api_key
from toothseg_jobs.store import open_store
from toothseg_service.testing import (
    CallbackSink,
    ServerProcess,
    model_for_tests,
    poll,
    upload,
    write_scan,
)

KEY = "test-key-0123456789"
SECRET = "lifecycle-callback-secret"
CALLBACKS = {
    "TOOTHSEG_CALLBACK_ALLOWLIST": "127.0.0.1",
    "TOOTHSEG_CALLBACK_SECRET": SECRET,
    "TOOTHSEG_CALLBACK_BACKOFF_S": 0.2,
}


def wait_callback(c: httpx.Client, sink: CallbackSink, jid: str, state: str) -> dict:
    """The one callback of job ``jid``, once delivered; checks there is exactly one, signed."""
    deadline = time.monotonic() + 30
    while (
        time.monotonic() < deadline
        and c.get(f"/v1/jobs/{jid}").json()["callback"]["state"] == "pending"
    ):
        time.sleep(0.1)
    assert c.get(f"/v1/jobs/{jid}").json()["callback"]["state"] == "delivered"
    time.sleep(1.0)  # a few pump ticks more: still one
    mine = [q for q in sink.requests if json.loads(q["body"])["job"]["id"] == jid]
    assert len(mine) == 1, mine
    q = mine[0]
    assert verify(
        q["body"],
        q["headers"]["x-toothseg-timestamp"],
        q["headers"]["x-toothseg-signature"],
        SECRET,
    )
    doc = json.loads(q["body"])
    assert doc["event"] == "job.finished" and doc["job"]["state"] == state
    return doc


def assert_problem(r: httpx.Response, status: int, code: str | None = None) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    doc = r.json()
    assert doc["status"] == status
    if code:
        assert doc["type"].endswith("/" + code), doc
    return doc


@pytest.fixture(scope="module")
def env(tmp_path_factory: pytest.TempPathFactory) -> dict:
    d = tmp_path_factory.mktemp("lifecycle")
    return {
        "dir": d,
        "data": d / "data",
        "scan": write_scan(d / "s.ply", n_faces=3000, seed=5),
        "large": write_scan(d / "l.ply", n_faces=30000, seed=6),
        "env": {
            "TOOTHSEG_DATA_DIR": d / "data",
            "TOOTHSEG_MODEL_PATH": model_for_tests(d),
            "TOOTHSEG_AUTH_ENABLED": "true",
            "TOOTHSEG_API_KEYS": hash_api_key(KEY),
            "TOOTHSEG_MAX_QUEUE_DEPTH": 3,
            "TOOTHSEG_RESULT_TTL_S": 6,
            "TOOTHSEG_SWEEP_INTERVAL_S": 0.5,
        },
    }


def authed(url: str) -> httpx.Client:
    return httpx.Client(base_url=url, timeout=30, headers={"Authorization": f"Bearer {KEY}"})


def test_idle_server_auth_backpressure_cancel_expiry(env: dict) -> None:
    srv = ServerProcess({**env["env"], "TOOTHSEG_WORKERS": 0}, env["dir"] / "idle.log")
    srv.start(wait_ready=False)
    try:
        with httpx.Client(base_url=srv.url, timeout=30) as anon, authed(srv.url) as c:
            # auth: no key / wrong key -> 401 problem with WWW-Authenticate; health stays open
            r = anon.get("/v1/jobs")
            assert_problem(r, 401, "unauthorized")
            assert r.headers["www-authenticate"].startswith("Bearer")
            assert_problem(anon.get("/v1/jobs", headers={"Authorization": "Bearer wrong"}), 401)
            assert_problem(upload(anon, env["scan"]), 401)
            assert anon.get("/livez").status_code == 200
            assert anon.get("/metrics").status_code == 200
            # not ready: no worker
            ready = anon.get("/readyz")
            assert ready.status_code == 503
            assert ready.json()["checks"]["workers"]["ok"] is False
            assert "no worker" in ready.json()["checks"]["workers"]["detail"]
            assert ready.json()["checks"]["storage"]["ok"] is True

            # fill the queue: 3 accepted, the 4th gets 503 + Retry-After
            ids = []
            for _ in range(3):
                r = upload(c, env["scan"])
                assert r.status_code == 202, r.text
                ids.append(r.json()["id"])
            r = upload(c, env["scan"])
            doc = assert_problem(r, 503, "queue-full")
            assert int(r.headers["retry-after"]) >= 1 and doc["queue_depth"] == 3
            assert c.get(f"/v1/jobs/{ids[0]}").json()["state"] == "queued"
            assert "retry-after" in c.get(f"/v1/jobs/{ids[0]}").headers
            # a queued job has no result yet
            assert_problem(c.get(f"/v1/jobs/{ids[0]}/result"), 409, "job-not-finished")

            # cancel a queued job -> 200 canceled, scan removed, then it expires (TTL 6 s)
            r = c.delete(f"/v1/jobs/{ids[2]}")
            assert r.status_code == 200 and r.json()["state"] == "canceled"
            assert r.json()["expires_at"] is not None
            job_dir = env["data"] / "jobs" / ids[2]
            assert not list(job_dir.glob("scan.*"))
            assert upload(c, env["scan"]).status_code == 202  # room again in the queue
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline and c.get(f"/v1/jobs/{ids[2]}").status_code != 404:
                time.sleep(0.2)
            assert_problem(c.get(f"/v1/jobs/{ids[2]}"), 404)
            assert not job_dir.exists()
            env["queued"] = [ids[0], ids[1]]
    finally:
        srv.kill(signal.SIGKILL)  # crash with jobs still queued


def test_restart_resumes_queued_and_running_jobs(env: dict) -> None:
    queued = env["queued"]
    srv = ServerProcess({**env["env"], "TOOTHSEG_WORKERS": 1}, env["dir"] / "r1.log")
    srv.start()
    try:
        with authed(srv.url) as c:
            for jid in queued:  # jobs queued before the crash complete after the restart
                job = poll(c, jid, timeout_s=60)
                assert job["state"] == "succeeded", job
                assert (
                    len(c.get(f"/v1/jobs/{jid}/result").json()["labels"])
                    == job["input"]["n_vertices"]
                )
            # now crash the server while a job is running
            jid = upload(c, env["large"]).json()["id"]
            job = poll(c, jid, until=("running", "succeeded", "failed"), interval_s=0.02)
            assert job["state"] == "running", job
    finally:
        srv.kill(signal.SIGKILL)
    srv2 = ServerProcess({**env["env"], "TOOTHSEG_WORKERS": 1}, env["dir"] / "r2.log")
    srv2.start()
    try:
        with authed(srv2.url) as c:
            job = poll(c, jid, timeout_s=90)
            assert job["state"] == "succeeded", job
            assert job["attempts"] == 2  # resumed: started once before the crash, once after
            # retention: succeeded jobs expire after the TTL (6 s here, fixed at submit) and the
            # sweeper deletes them
            assert job["expires_at"] is not None
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline and c.get(f"/v1/jobs/{jid}").status_code != 404:
                time.sleep(0.2)
            assert_problem(c.get(f"/v1/jobs/{jid}"), 404)
            assert not (env["data"] / "jobs" / jid).exists()
    finally:
        srv2.stop()


def test_failed_job_reports_problem(env: dict, tmp_path: Path) -> None:
    """A scan that parses but is not a jaw fails asynchronously with a problem object."""
    import trimesh

    flat = tmp_path / "plate.ply"
    plate = trimesh.creation.box(extents=(40.0, 30.0, 2.0)).subdivide().subdivide()
    flat.write_bytes(plate.export(file_type="ply"))
    srv = ServerProcess(
        {**env["env"], "TOOTHSEG_WORKERS": 1, "TOOTHSEG_AUTH_ENABLED": "false"},
        env["dir"] / "f.log",
    )
    srv.start()
    try:
        with httpx.Client(base_url=srv.url, timeout=30) as c:
            r = upload(c, flat)
            # the upload only sniffs format and size; the worker's validation refuses the plate
            assert r.status_code == 202, r.text
            job = poll(c, r.json()["id"], timeout_s=60)
            assert job["state"] == "failed", job
            err = job["error"]
            assert (
                err["status"] == 422 and err["type"] == "https://toothseg.dev/problems/not-a-jaw"
            ), err
            assert err["title"] == "NotAJawError"
            assert "Traceback" not in err["detail"]
            assert_problem(c.get(f"/v1/jobs/{job['id']}/result"), 409, "job-has-no-result")
    finally:
        srv.stop()


def test_embedded_time_limit_fails_job_and_respawns_worker(env: dict, tmp_path: Path) -> None:
    """A job past TOOTHSEG_TASK_TIME_LIMIT_S is failed with a time-limit problem, its worker
    process is killed and replaced, and the next job still runs."""
    import trimesh

    # 200k faces take well over 0.5 s on any machine (load + repair + map alone)
    huge = write_scan(tmp_path / "huge.ply", n_faces=200000, seed=9)
    sink = CallbackSink()
    srv = ServerProcess(
        {
            **env["env"],
            "TOOTHSEG_WORKERS": 1,
            "TOOTHSEG_AUTH_ENABLED": "false",
            "TOOTHSEG_TASK_SOFT_TIME_LIMIT_S": 0.25,
            "TOOTHSEG_TASK_TIME_LIMIT_S": 0.5,
            **CALLBACKS,
        },
        env["dir"] / "tl.log",
    )
    srv.start()
    try:
        with httpx.Client(base_url=srv.url, timeout=30) as c:
            job = poll(c, upload(c, huge, callback_url=sink.url).json()["id"], timeout_s=60)
            assert job["state"] == "failed", job
            assert (
                job["error"]["type"].endswith("/time-limit") and "0.5 s" in job["error"]["detail"]
            )
            # the time limit is a terminal state like any other: exactly one callback (item 7)
            doc = wait_callback(c, sink, job["id"], "failed")
            assert doc["job"]["error"]["type"].endswith("/time-limit")
            srv.wait("/readyz", timeout_s=60)  # a fresh worker process took over
            # the next job runs to the pipeline's own verdict: a small flat plate (a few ms to
            # load and validate, far below the 0.5 s limit) is refused as not a jaw, which
            # only a worker that claimed and ran it can decide
            plate = tmp_path / "plate.ply"
            plate.write_bytes(
                trimesh.creation.box(extents=(40.0, 30.0, 2.0)).subdivide().export(file_type="ply")
            )
            nxt = poll(c, upload(c, plate).json()["id"], timeout_s=60)
            assert nxt["state"] == "failed" and nxt["error"]["type"].endswith("/not-a-jaw"), nxt
            assert nxt["attempts"] == 1, nxt
    finally:
        srv.stop()
        sink.close()


def test_api_reaper_fails_the_job_of_a_hung_worker(env: dict, tmp_path: Path) -> None:
    """Item 9: a worker that stops sending heartbeats (here: SIGSTOP, so it never exits and the
    pool supervisor sees nothing) has its job taken back by the API's reaper, failed as
    worker-lost after TOOTHSEG_MAX_ATTEMPTS=1, with its callback (item 7)."""
    sink = CallbackSink()
    data = tmp_path / "data"
    srv = ServerProcess(
        {
            **env["env"],
            "TOOTHSEG_DATA_DIR": data,
            "TOOTHSEG_WORKERS": 1,
            "TOOTHSEG_AUTH_ENABLED": "false",
            "TOOTHSEG_MAX_ATTEMPTS": 1,
            "TOOTHSEG_WORKER_HEARTBEAT_S": 0.3,
            "TOOTHSEG_WORKER_DEAD_AFTER_S": 1.5,
            **CALLBACKS,
        },
        tmp_path / "reap.log",
    )
    srv.start()
    pid = None
    store = open_store(f"sqlite:///{data / 'jobs.sqlite3'}")
    try:
        with httpx.Client(base_url=srv.url, timeout=30) as c:
            jid = upload(c, env["large"], callback_url=sink.url).json()["id"]
            job = poll(c, jid, until=("running", "succeeded", "failed"), interval_s=0.02)
            assert job["state"] == "running", job
            (pid,) = [int(w["pid"]) for w in store.workers()]
            os.kill(pid, signal.SIGSTOP)
            # 1.5 s without heartbeats; the generous bound is for a loaded machine
            job = poll(c, jid, timeout_s=90)
            assert job["state"] == "failed", job
            assert (
                job["error"]["type"].endswith("/worker-lost")
                and "heartbeats" in job["error"]["detail"]
            )
            wait_callback(c, sink, jid, "failed")
            # the worker wakes up (its late writes are refused: CAS), unless the pool killed it
            # first for its silence (stopped inside a write, it held the store's lock)
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGCONT)
            pid = None
            time.sleep(2.0)
            assert c.get(f"/v1/jobs/{jid}").json()["state"] == "failed"
    finally:
        if pid is not None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGCONT)
        store.close()
        srv.stop()
        sink.close()
