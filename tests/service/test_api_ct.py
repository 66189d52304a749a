"""``POST /v1/ct`` over real HTTP: a uvicorn subprocess with its embedded worker process
reconstructs the teeth of a small phantom volume (issue 13, item 7); then the same through
a Celery worker on the real Redis.  The upload's own refusals and the tenancy rules are
also in the in-process layer (test_api_ct_inprocess.py)."""

from __future__ import annotations

import hashlib
import hmac
import io
import json
import time
import uuid
import zipfile
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import trimesh
from services import redis_or_skip

from toothseg.ct.phantom import make_phantom
from toothseg.io.volume import Volume, write_dicom_series, write_nifti
from toothseg_jobs.settings import hash_api_key
from toothseg_service.testing import (
    CallbackSink,
    CeleryWorkerProcess,
    ServerProcess,
    model_for_tests,
)

KEY_A, KEY_B = "ct-tenant-a-0123456789", "ct-tenant-b-0123456789"
SECRET = "ct-callback-secret-0123"
ALL_FDI = [q * 10 + i for q in (1, 2, 3, 4) for i in range(1, 9)]
TEETH = [31, 32, 41, 42]
PROBLEM = "application/problem+json"
TERMINAL = ("succeeded", "failed", "canceled")


def phantom(keep: list[int], seed: int = 7) -> Volume:
    """A small lower-jaw phantom at 0.5 mm with only the teeth ``keep``."""
    return make_phantom(
        spacing=(0.5, 0.5, 0.5),
        missing=[c for c in ALL_FDI if c not in keep],
        jaws=("lower",),
        seed=seed,
        supersample=1,
    ).volume


def client(url: str, key: str) -> httpx.Client:
    return httpx.Client(base_url=url, timeout=60, headers={"Authorization": f"Bearer {key}"})


def post_volume(c: httpx.Client, path: Path, **fields: str) -> httpx.Response:
    with open(path, "rb") as fh:
        return c.post(
            "/v1/ct", files={"file": (path.name, fh, "application/octet-stream")}, data=fields
        )


def poll_ct(c: httpx.Client, jid: str, timeout_s: float = 120.0) -> tuple[dict, list[str]]:
    """The job once terminal, and the stages seen while it ran."""
    deadline = time.monotonic() + timeout_s
    stages: list[str] = []
    while time.monotonic() < deadline:
        r = c.get(f"/v1/ct/{jid}")
        assert r.status_code == 200, r.text
        job = r.json()
        if job["stage"] and (not stages or stages[-1] != job["stage"]):
            stages.append(job["stage"])
        if job["state"] in TERMINAL:
            return job, stages
        time.sleep(0.05)
    raise TimeoutError(f"CT job {jid} not finished after {timeout_s} s")


def problem(r: httpx.Response, status: int, code: str) -> dict[str, Any]:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM), r.headers
    doc = r.json()
    assert doc["type"] == f"https://toothseg.dev/problems/{code}", doc
    return doc


def check_teeth_glb(data: bytes, fdi: list[int]) -> None:
    """One node ``tooth_NN`` per tooth, each a closed, consistently wound, outward mesh."""
    assert data[:4] == b"glTF"
    scene = trimesh.load(io.BytesIO(data), file_type="glb", process=False)
    assert sorted(scene.graph.nodes_geometry) == [f"tooth_{n:02d}" for n in fdi]
    for node in scene.graph.nodes_geometry:
        _, geom = scene.graph[node]
        mesh = scene.geometry[geom]
        assert mesh.is_watertight and mesh.is_winding_consistent, node
        assert mesh.volume > 20.0, (node, mesh.volume)  # outward: positive volume, mm³


@pytest.fixture(scope="module")
def env(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    d = tmp_path_factory.mktemp("ctapi")
    write_nifti(phantom(TEETH), d / "cbct.nii.gz")
    write_nifti(phantom([31, 32, 33, 34, 41, 42, 43, 44], seed=3), d / "larger.nii.gz")
    write_nifti(
        Volume(np.zeros((30, 30, 30), np.float32), np.diag([0.5, 0.5, 0.5, 1.0])),
        d / "empty.nii.gz",
    )
    return {"dir": d}


def test_ct_job_end_to_end_embedded(env: dict[str, Any]) -> None:
    d: Path = env["dir"]
    sink = CallbackSink()
    srv = ServerProcess(
        {
            "TOOTHSEG_DATA_DIR": d / "data",
            "TOOTHSEG_MODEL_PATH": model_for_tests(d),
            "TOOTHSEG_WORKERS": 1,
            "TOOTHSEG_AUTH_ENABLED": "true",
            "TOOTHSEG_API_KEYS": f"{hash_api_key(KEY_A)},{hash_api_key(KEY_B)}",
            "TOOTHSEG_CALLBACK_ALLOWLIST": "127.0.0.1",
            "TOOTHSEG_CALLBACK_SECRET": SECRET,
            "TOOTHSEG_RESULT_TTL_S": 20,
            "TOOTHSEG_SWEEP_INTERVAL_S": 0.5,
        },
        d / "server.log",
    )
    srv.start()
    try:
        with client(srv.url, KEY_A) as a, client(srv.url, KEY_B) as b:
            t0 = time.monotonic()
            up = post_volume(a, d / "cbct.nii.gz", jaw="lower", callback_url=sink.url)
            assert up.status_code == 202, up.text
            jid = up.json()["id"]
            assert up.headers["location"] == f"/v1/ct/{jid}"
            job, stages = poll_ct(a, jid)
            wall = time.monotonic() - t0
            print(f"CT job wall time (upload to succeeded, {len(TEETH)} teeth): {wall:.2f} s")
            assert job["state"] == "succeeded", (job, srv.log())
            # progress went through the reconstruction's stages, in order
            order = ["load", "smooth", "threshold", "crop", "mask", "separate", "level_set",
                     "meshes", "measure", "occlusal_plane", "numbering", "bone",
                     "checks"]  # fmt: skip
            stages = [s for s in stages if s != "starting"]  # (the claim's stage)
            assert stages and all(s in order for s in stages), stages
            assert [order.index(s) for s in stages] == sorted(order.index(s) for s in stages)
            assert set(order) <= set(job["timings_ms"]), job["timings_ms"]
            res = job["result"]
            assert res["fdi"] == TEETH and res["n_teeth"] == 4 and res["frame"] == "RAS"
            assert res["watertight"] is True and res["spacing"] == [0.5, 0.5, 0.5]
            assert job["links"]["result_glb"] == f"/v1/ct/{jid}/result?format=glb"

            # the GLB: one closed mesh per tooth; ETag and 304 as for segmentation results
            identity = {"Accept-Encoding": "identity"}
            r = a.get(f"/v1/ct/{jid}/result", params={"format": "glb"}, headers=identity)
            assert r.status_code == 200 and r.headers["content-type"] == "model/gltf-binary"
            assert r.headers["etag"] == f'"{res["files"]["glb"]["sha256"]}"'
            assert hashlib.sha256(r.content).hexdigest() == res["files"]["glb"]["sha256"]
            check_teeth_glb(r.content, TEETH)
            again = a.get(
                f"/v1/ct/{jid}/result",
                params={"format": "glb"},
                headers={"If-None-Match": r.headers["etag"], **identity},
            )
            assert again.status_code == 304
            # the JSON, gzip on request; the same file at /v1/jobs/{id}/result
            r = a.get(f"/v1/ct/{jid}/result", headers={"Accept-Encoding": "gzip"})
            assert r.status_code == 200 and r.headers["content-encoding"] == "gzip"
            doc = r.json()
            assert doc["frame"] == "RAS" and doc["spacing"] == [0.5, 0.5, 0.5]
            assert doc["threshold_hu"] == res["threshold_hu"] > 0
            assert set(doc["timings_ms"]) >= {"load", "meshes", "total"}
            assert [t["fdi"] for t in doc["teeth"]] == TEETH
            for t in doc["teeth"]:
                assert t["watertight"] is True and 5.0 < t["root_length_mm"] < 25.0, t
                assert len(t["apex"]) == len(t["axis_origin"]) == 3
                assert abs(np.linalg.norm(t["axis_direction"]) - 1.0) < 1e-3
            assert a.get(f"/v1/jobs/{jid}/result").content == json.dumps(doc, indent=1).encode()

            # tenancy: the other key sees nothing of it
            for r in (
                b.get(f"/v1/ct/{jid}"),
                b.get(f"/v1/ct/{jid}/result", params={"format": "glb"}),
                b.delete(f"/v1/ct/{jid}"),
                b.get(f"/v1/jobs/{jid}"),
            ):
                problem(r, 404, "job-not-found")
            assert [j["id"] for j in b.get("/v1/jobs").json()["items"]] == []
            problem(httpx.get(f"{srv.url}/v1/ct/{jid}"), 401, "unauthorized")

            # exactly one signed callback for the terminal state
            deadline = time.monotonic() + 30
            while not sink.requests and time.monotonic() < deadline:
                time.sleep(0.1)
            assert len(sink.requests) == 1
            hook = sink.requests[0]
            body = json.loads(hook["body"])
            assert body["job"]["id"] == jid and body["job"]["kind"] == "ct"
            ts = hook["headers"]["x-toothseg-timestamp"]
            mac = hmac.new(SECRET.encode(), ts.encode() + b"." + hook["body"], hashlib.sha256)
            assert hook["headers"]["x-toothseg-signature"] == f"sha256={mac.hexdigest()}"

            # a volume that passes the header checks but holds no tooth fails its job with the
            # library's problem document
            bad, _ = poll_ct(a, post_volume(a, d / "empty.nii.gz").json()["id"])
            assert bad["state"] == "failed", bad
            assert bad["error"]["type"].endswith("/no-teeth") and bad["error"]["status"] == 422
            problem(a.get(f"/v1/ct/{bad['id']}/result"), 409, "job-has-no-result")

            # a bad upload is refused before it is queued
            zbuf = io.BytesIO()
            with zipfile.ZipFile(zbuf, "w") as zf:
                zf.writestr("../escape.dcm", b"x")
            r = a.post("/v1/ct", files={"file": ("series.zip", zbuf.getvalue())})
            problem(r, 422, "unsafe-archive")
            problem(
                a.post("/v1/ct", files={"file": ("x.nii", b"not a volume" * 40)}),
                422,
                "volume-format",
            )

            # cancel while running: stops at the next stage boundary
            run = post_volume(a, d / "larger.nii.gz").json()["id"]
            deadline = time.monotonic() + 60
            while (
                a.get(f"/v1/ct/{run}").json()["state"] == "queued" and time.monotonic() < deadline
            ):
                time.sleep(0.02)
            r = a.delete(f"/v1/ct/{run}")
            assert r.status_code == 202 and r.json()["cancel_requested"] is True, r.text
            canceled, _ = poll_ct(a, run)
            assert canceled["state"] == "canceled", canceled
            assert not (d / "data" / "jobs" / run / "result.glb").exists()

            # TTL: the finished job and its result files are deleted once it expires
            assert (d / "data" / "jobs" / jid / "result.glb").exists()
            deadline = time.monotonic() + 40
            while a.get(f"/v1/ct/{jid}").status_code == 200 and time.monotonic() < deadline:
                time.sleep(0.2)
            problem(a.get(f"/v1/ct/{jid}/result"), 404, "job-not-found")
            assert not (d / "data" / "jobs" / jid).exists()
    finally:
        srv.stop()
        sink.close()


def test_cancel_a_queued_ct_job_over_http(env: dict[str, Any]) -> None:
    d: Path = env["dir"]
    srv = ServerProcess(
        {"TOOTHSEG_DATA_DIR": d / "idle", "TOOTHSEG_WORKERS": 0}, d / "idle.log"
    ).start(wait_ready=False)
    try:
        with httpx.Client(base_url=srv.url, timeout=60) as c:
            jid = post_volume(c, d / "cbct.nii.gz").json()["id"]
            assert c.get(f"/v1/ct/{jid}").json()["state"] == "queued"
            r = c.delete(f"/v1/ct/{jid}")
            assert r.status_code == 200 and r.json()["state"] == "canceled", r.text
            assert not list((d / "idle" / "jobs" / jid).glob("scan.*"))
    finally:
        srv.stop()


@pytest.mark.redis
def test_ct_job_through_celery(env: dict[str, Any], tmp_path: Path) -> None:
    """Scale-out: the API alone (no pool) on Redis, a real Celery worker runs the CT job; the
    volume goes as a zip of a DICOM series this time."""
    redis_or_skip(13)
    write_dicom_series(phantom(TEETH), tmp_path / "dcm")
    with zipfile.ZipFile(tmp_path / "series.zip", "w") as zf:
        for f in sorted((tmp_path / "dcm").iterdir()):
            zf.write(f, f"series/{f.name}")
    cfg = {
        "TOOTHSEG_BROKER_URL": "redis://127.0.0.1:6379/13",
        "TOOTHSEG_REDIS_PREFIX": f"tsct-{uuid.uuid4().hex[:8]}:",
        "TOOTHSEG_DATA_DIR": tmp_path / "data",
        "TOOTHSEG_MODEL_PATH": model_for_tests(tmp_path),
        "TOOTHSEG_WORKER_HEARTBEAT_S": 0.5,
        "TOOTHSEG_WORKER_DEAD_AFTER_S": 5,
    }
    api = ServerProcess(cfg, tmp_path / "api.log")
    worker = CeleryWorkerProcess(cfg, tmp_path / "worker.log", name=f"ct-{uuid.uuid4().hex[:6]}")
    try:
        api.start(wait_ready=False)
        worker.start()
        with httpx.Client(base_url=api.url, timeout=60) as c:
            up = post_volume(c, tmp_path / "series.zip")
            assert up.status_code == 202, up.text
            assert up.json()["input"]["format"] == "dicom"
            job, _ = poll_ct(c, up.json()["id"])
            assert job["state"] == "succeeded", (job, worker.log())
            assert job["result"]["fdi"] == TEETH
            check_teeth_glb(c.get(f"/v1/ct/{job['id']}/result?format=glb").content, TEETH)
            doc = c.get(f"/v1/ct/{job['id']}/result?format=json").json()
            assert [t["fdi"] for t in doc["teeth"]] == TEETH
    finally:
        worker.stop()
        api.stop()
