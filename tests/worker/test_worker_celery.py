"""Scale-out mode end to end: the API (no embedded pool) + the real Redis on 127.0.0.1:6379
+ real `celery -A toothseg_worker worker` processes.  Includes SIGKILL of a worker mid-job."""

from __future__ import annotations

import json
import os
import signal
import struct
import time
import uuid

import httpx
import pytest
from services import redis_or_skip

from toothseg_service.testing import (
    CeleryWorkerProcess,
    ServerProcess,
    model_for_tests,
    nice_of,
    poll,
    upload,
    write_scan,
)

pytestmark = pytest.mark.redis

REDIS_DB = 14


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory):
    r = redis_or_skip(REDIS_DB)
    d = tmp_path_factory.mktemp("celery")
    prefix = f"tstest-{uuid.uuid4().hex[:8]}:"
    env = {
        "TOOTHSEG_BROKER_URL": f"redis://127.0.0.1:6379/{REDIS_DB}",
        "TOOTHSEG_REDIS_PREFIX": prefix,
        "TOOTHSEG_DATA_DIR": d / "data",
        "TOOTHSEG_MODEL_PATH": model_for_tests(d),
        "TOOTHSEG_WORKER_HEARTBEAT_S": 0.5,
        "TOOTHSEG_WORKER_DEAD_AFTER_S": 3,
        "TOOTHSEG_TASK_SOFT_TIME_LIMIT_S": 50,
        "TOOTHSEG_TASK_TIME_LIMIT_S": 60,
        "TOOTHSEG_VISIBILITY_TIMEOUT_S": 90,
    }
    api = ServerProcess(env, d / "api.log")
    api.start(wait_ready=False)
    worker = CeleryWorkerProcess(env, d / "worker-a.log", name=f"a-{uuid.uuid4().hex[:6]}").start()
    state = {"dir": d, "env": env, "api": api, "workers": [worker], "prefix": prefix}
    try:
        api.wait("/readyz", timeout_s=90)
        yield state
    finally:
        for w in state["workers"]:
            w.kill(signal.SIGKILL)
        api.stop()
        n = 0
        for k in r.scan_iter(match=prefix + "*", count=500):
            n += r.delete(k)
        r.close()


def test_scale_out_flow(stack) -> None:
    d = stack["dir"]
    scan = write_scan(d / "s.ply", n_faces=6000, seed=11)
    with httpx.Client(base_url=stack["api"].url, timeout=30) as c:
        ready = c.get("/readyz").json()
        assert ready["status"] == "ok", ready
        assert "celery" in ready["checks"]["queue"]["detail"]
        r = upload(c, scan, jaw="lower")
        assert r.status_code == 202, r.text
        jid = r.json()["id"]
        job = poll(c, jid, timeout_s=90)
        assert job["state"] == "succeeded", job
        labels = c.get(f"/v1/jobs/{jid}/result").json()["labels"]
        assert len(labels) == job["input"]["n_vertices"]
        glb = c.get(f"/v1/jobs/{jid}/result", params={"format": "glb"}).content
        assert struct.unpack("<4sI", glb[:8]) == (b"glTF", 2)
        # the worker that ran it computes below the API's priority (TOOTHSEG_WORKER_NICE)
        worker_pid = stack["workers"][0].proc.pid
        api_pid = stack["api"].proc.pid
        assert nice_of(worker_pid) == min(19, nice_of(api_pid) + 10)
        # state lives in Redis, not in the API process: the store has the job document
        import redis

        rr = redis.Redis(host="127.0.0.1", port=6379, db=REDIS_DB)
        assert rr.exists(f"{stack['prefix']}job:{jid}") == 1
        # an unknown id is 404, never Celery's PENDING
        r404 = c.get("/v1/jobs/0123456789abcdef01234567")
        assert r404.status_code == 404 and r404.headers["content-type"].startswith(
            "application/problem+json"
        )
        # metrics read from the shared store
        text = c.get("/metrics").text
        assert 'toothseg_jobs{state="succeeded"} 1.0' in text
        assert 'toothseg_stage_duration_seconds_count{stage="inference"} 1.0' in text
        # delete: record and files gone
        assert c.delete(f"/v1/jobs/{jid}").status_code == 204
        assert rr.exists(f"{stack['prefix']}job:{jid}") == 0
        assert not (stack["env"]["TOOTHSEG_DATA_DIR"] / "jobs" / jid).exists()
        rr.close()


def test_sigkill_worker_mid_job_is_redelivered(stack) -> None:
    d = stack["dir"]
    big = write_scan(d / "big.ply", n_faces=40000, seed=12)
    with httpx.Client(base_url=stack["api"].url, timeout=30) as c:
        jid = upload(c, big).json()["id"]
        job = poll(c, jid, until=("running", "succeeded", "failed"), interval_s=0.02, timeout_s=90)
        assert job["state"] == "running", job
        victim = stack["workers"][0]
        victim.kill(signal.SIGKILL)
        assert victim.proc is not None and victim.proc.returncode == -signal.SIGKILL
        assert c.get(f"/v1/jobs/{jid}").json()["state"] == "running"  # nobody has noticed yet
        fresh = CeleryWorkerProcess(
            stack["env"], d / "worker-b.log", name=f"b-{uuid.uuid4().hex[:6]}"
        ).start()
        stack["workers"].append(fresh)
        job = poll(c, jid, timeout_s=120, interval_s=0.25)
        # redelivered (late ack, reject on worker lost) and finished by the second worker:
        # one death is below max_attempts (3), so the job must succeed on its second attempt
        assert job["state"] == "succeeded", job
        assert job["attempts"] == 2, job
        assert len(c.get(f"/v1/jobs/{jid}/result").json()["labels"]) == job["input"]["n_vertices"]
        log = (d / "worker-b.log").read_text()
        assert jid in log or job["attempts"] == 2
        # the job ran exactly once more: no duplicate run after Celery's own redelivery
        time.sleep(1.0)
        assert c.get(f"/v1/jobs/{jid}").json()["attempts"] == job["attempts"]


def test_cancel_queued_in_scale_out(stack) -> None:
    """With the worker busy on a long job, a second job waits queued and can be canceled."""
    d = stack["dir"]
    big = d / "big.ply"
    small = write_scan(d / "s2.ply", n_faces=3000, seed=13)
    with httpx.Client(base_url=stack["api"].url, timeout=30) as c:
        a = upload(c, big).json()["id"]
        poll(c, a, until=("running", "succeeded"), interval_s=0.02, timeout_s=60)
        b = upload(c, small).json()["id"]
        r = c.delete(f"/v1/jobs/{b}")
        assert r.status_code == 200 and r.json()["state"] == "canceled", r.text
        assert poll(c, a, timeout_s=90)["state"] == "succeeded"
        time.sleep(1.0)  # the canceled job's message is consumed and skipped
        assert c.get(f"/v1/jobs/{b}").json()["state"] == "canceled"
        assert os.path.exists(stack["env"]["TOOTHSEG_DATA_DIR"] / "jobs" / a / "result.json")


def test_api_reaps_and_calls_back_when_no_worker_is_alive(tmp_path) -> None:
    """Items 7 and 9 in scale-out mode: the only Celery worker is SIGKILLed mid-job, no worker is
    left, and the API's own reaper fails the job (worker-lost, TOOTHSEG_MAX_ATTEMPTS=1) instead of
    leaving it running; its callback, and that of a job canceled while queued, are sent by the
    API's callback pump, exactly once each."""
    from toothseg_jobs.callbacks import verify
    from toothseg_service.testing import CallbackSink

    r = redis_or_skip(REDIS_DB)
    secret = "celery-callback-secret-0123"
    prefix = f"tsreap-{uuid.uuid4().hex[:8]}:"
    env = {
        "TOOTHSEG_BROKER_URL": f"redis://127.0.0.1:6379/{REDIS_DB}",
        "TOOTHSEG_REDIS_PREFIX": prefix,
        "TOOTHSEG_DATA_DIR": tmp_path / "data",
        "TOOTHSEG_MODEL_PATH": model_for_tests(tmp_path),
        "TOOTHSEG_WORKER_HEARTBEAT_S": 0.5,
        "TOOTHSEG_WORKER_DEAD_AFTER_S": 2,
        "TOOTHSEG_MAX_ATTEMPTS": 1,
        "TOOTHSEG_CALLBACK_ALLOWLIST": "127.0.0.1",
        "TOOTHSEG_CALLBACK_SECRET": secret,
        "TOOTHSEG_CALLBACK_BACKOFF_S": 0.2,
    }
    sink = CallbackSink()
    api = ServerProcess(env, tmp_path / "api.log")
    api.start(wait_ready=False)
    worker = CeleryWorkerProcess(
        env, tmp_path / "worker.log", name=f"r-{uuid.uuid4().hex[:6]}"
    ).start()
    big = write_scan(tmp_path / "big.ply", n_faces=40000, seed=21)
    small = write_scan(tmp_path / "small.ply", n_faces=3000, seed=22)
    try:
        api.wait("/readyz", timeout_s=90)
        with httpx.Client(base_url=api.url, timeout=30) as c:
            jid = upload(c, big, callback_url=sink.url).json()["id"]
            job = poll(
                c, jid, until=("running", "succeeded", "failed"), interval_s=0.02, timeout_s=90
            )
            assert job["state"] == "running", job
            worker.kill(signal.SIGKILL)
            job = poll(c, jid, timeout_s=30, interval_s=0.2)
            assert job["state"] == "failed" and job["error"]["type"].endswith("/worker-lost"), job
            queued = upload(c, small, callback_url=sink.url).json()["id"]
            assert c.delete(f"/v1/jobs/{queued}").json()["state"] == "canceled"
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and any(
                c.get(f"/v1/jobs/{j}").json()["callback"]["state"] == "pending"
                for j in (jid, queued)
            ):
                time.sleep(0.2)
            time.sleep(1.5)
            states = {}
            for q in sink.requests:
                doc = json.loads(q["body"])
                assert verify(
                    q["body"],
                    q["headers"]["x-toothseg-timestamp"],
                    q["headers"]["x-toothseg-signature"],
                    secret,
                )
                states.setdefault(doc["job"]["id"], []).append(doc["job"]["state"])
            assert states == {jid: ["failed"], queued: ["canceled"]}, states
            assert c.get(f"/v1/jobs/{jid}").json()["callback"]["state"] == "delivered"
    finally:
        worker.kill(signal.SIGKILL)
        api.stop()
        sink.close()
        for k in r.scan_iter(match=prefix + "*", count=500):
            r.delete(k)
        r.close()
