"""Interactive partition in scale-out mode: two API processes (no embedded pool), the real
Redis on 127.0.0.1:6379 and a real ``celery -A toothseg_worker worker``.  A mesh pre-computed by the
Celery worker is partitioned by whichever API process gets the clicks: each reads the
context from the shared storage."""

from __future__ import annotations

import signal
import time
import uuid

import httpx
import numpy as np
import pytest
from services import redis_or_skip
from test_api_meshes import assert_problem, gap_point, poll_mesh, upload_mesh

from toothseg.eval.synthetic import make_jaw
from toothseg_service.testing import CeleryWorkerProcess, ServerProcess, model_for_tests, write_scan

pytestmark = pytest.mark.redis

#: not the database of tests/worker/test_worker_celery.py: its workers must not take our tasks
REDIS_DB = 12


def test_mesh_from_celery_is_partitioned_by_any_api_process(tmp_path) -> None:
    r = redis_or_skip(REDIS_DB)
    prefix = f"tsmesh-{uuid.uuid4().hex[:8]}:"
    env = {
        "TOOTHSEG_BROKER_URL": f"redis://127.0.0.1:6379/{REDIS_DB}",
        "TOOTHSEG_REDIS_PREFIX": prefix,
        "TOOTHSEG_DATA_DIR": tmp_path / "data",
        "TOOTHSEG_MODEL_PATH": model_for_tests(tmp_path),
        "TOOTHSEG_WORKER_HEARTBEAT_S": 0.5,
        "TOOTHSEG_WORKER_DEAD_AFTER_S": 3,
    }
    jaw = make_jaw(jaw="lower", n_faces=8000, seed=3)
    scan = write_scan(tmp_path / "lower.ply", n_faces=8000, seed=3)
    clicks = {"points": [gap_point(jaw, 45, 44), gap_point(jaw, 44, 43)]}
    api_a = ServerProcess(env, tmp_path / "api-a.log")
    api_b = ServerProcess(env, tmp_path / "api-b.log")
    worker = CeleryWorkerProcess(env, tmp_path / "worker.log", name=f"m-{uuid.uuid4().hex[:6]}")
    try:
        api_a.start(wait_ready=False)
        api_b.start(wait_ready=False)
        with (
            httpx.Client(base_url=api_a.url, timeout=60) as a,
            httpx.Client(base_url=api_b.url, timeout=60) as b,
        ):
            up = upload_mesh(a, scan, jaw="lower")
            assert up.status_code == 202, up.text
            mid = up.json()["id"]
            # no worker runs yet, so the mesh is certainly still queued: 409 + Retry-After
            doc = assert_problem(
                b.post(f"/v1/meshes/{mid}/partitions", json=clicks), 409, "mesh-not-ready"
            )
            assert doc["state"] == "queued"
            assert (
                int(b.post(f"/v1/meshes/{mid}/partitions", json=clicks).headers["retry-after"]) >= 1
            )
            assert b.get(f"/v1/meshes/{mid}").json()["state"] == "queued"

            worker.start()
            done = poll_mesh(b, mid, timeout_s=120)
            assert done["state"] == "succeeded", done
            assert done["result"]["n_vertices"] == len(jaw.mesh.vertices)
            assert (tmp_path / "data" / "jobs" / mid / "partition.npz").exists()
            # the job document lives in Redis, not in either API process
            assert r.exists(f"{prefix}job:{mid}") == 1

            answers = []
            for c in (b, a, b):
                res = c.post(f"/v1/meshes/{mid}/partitions", json=clicks)
                assert res.status_code == 200, res.text
                answers.append((res.headers["x-context-cache"], res.json()))
            # each process loaded the context once from the shared storage, then kept it
            assert [h for h, _ in answers] == ["miss", "miss", "hit"]
            ids = np.asarray(answers[0][1]["vertices"])
            assert all(np.array_equal(ids, doc["vertices"]) for _, doc in answers)
            assert (jaw.labels[ids] == 44).mean() > 0.6

            # labels saved through one process are read back through the other
            put = a.put(
                f"/v1/meshes/{mid}/labels",
                json={"teeth": [{"fdi": 44, "vertices": ids.tolist()}], "keep_automatic": False},
            )
            assert put.status_code == 200, put.text
            got = b.get(f"/v1/meshes/{mid}/labels").json()
            labels = np.asarray(got["labels"])
            assert set(np.flatnonzero(labels == 44).tolist()) == set(ids.tolist())
            assert set(np.unique(labels).tolist()) == {0, 44}
    finally:
        worker.kill(signal.SIGKILL)
        api_a.stop()
        api_b.stop()
        time.sleep(0.2)
        for k in r.scan_iter(match=prefix + "*", count=500):
            r.delete(k)
        r.close()
