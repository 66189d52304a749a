"""``POST /v1/reconstructions`` over real HTTP: a uvicorn subprocess with its embedded worker
process completes the teeth of a small CT / optical phantom pair (issue 14, item 6), from an
optical upload and from a segmentation job's scan; the failures (no teeth, the other jaw)
fail their jobs with a problem; then the same through a Celery worker on the real Redis,
with the TTL.  The upload's own refusals are in test_api_reconstructions_inprocess.py."""

from __future__ import annotations

import hashlib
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
from recon_pairs import write_pair_files
from scipy.spatial import cKDTree
from services import redis_or_skip

from toothseg.ct.recon_eval import registration_errors
from toothseg_jobs.settings import hash_api_key
from toothseg_service.recon_schemas import ReconstructionResultDocument
from toothseg_service.testing import CeleryWorkerProcess, ServerProcess, model_for_tests

KEY_A, KEY_B = "recon-tenant-a-0123456789", "recon-tenant-b-0123456789"
PROBLEM = "application/problem+json"
TERMINAL = ("succeeded", "failed", "canceled")
STAGES = ["load_optical", "ct", "registration", "cosegment", "fusion"]


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    return write_pair_files(tmp_path_factory.mktemp("reconapi"))


def client(url: str, key: str | None = None) -> httpx.Client:
    headers = {"Authorization": f"Bearer {key}"} if key else {}
    return httpx.Client(base_url=url, timeout=60, headers=headers)


def submit(
    c: httpx.Client, volume: Path, optical: Path | None = None, **fields: str
) -> httpx.Response:
    parts: dict[str, Any] = {"file": (volume.name, volume.read_bytes())}
    if optical is not None:
        parts["optical"] = (optical.name, optical.read_bytes())
    return c.post("/v1/reconstructions", files=parts, data=fields)


def poll(
    c: httpx.Client, path: str, timeout_s: float = 180.0
) -> tuple[dict[str, Any], list[str], list[float]]:
    """The job once terminal, the stages seen while it ran and its progress values."""
    deadline = time.monotonic() + timeout_s
    stages: list[str] = []
    progress: list[float] = []
    while time.monotonic() < deadline:
        r = c.get(path)
        assert r.status_code == 200, r.text
        job = r.json()
        progress.append(job["progress"])
        if job["stage"] and (not stages or stages[-1] != job["stage"]):
            stages.append(job["stage"])
        if job["state"] in TERMINAL:
            return job, stages, progress
        time.sleep(0.05)
    raise TimeoutError(f"{path} not finished after {timeout_s} s")


def done(c: httpx.Client, r: httpx.Response) -> dict[str, Any]:
    assert r.status_code == 202, r.text
    return poll(c, f"/v1/reconstructions/{r.json()['id']}")[0]


def problem(r: httpx.Response, status: int, code: str) -> dict[str, Any]:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM), r.headers
    doc = r.json()
    assert doc["type"] == f"https://toothseg.dev/problems/{code}", doc
    return doc


def failed_with(job: dict[str, Any], code: str, title: str, *words: str) -> None:
    """The job failed with a one-line problem of ``code`` naming ``words``."""
    assert job["state"] == "failed", job
    err = job["error"]
    assert err["type"] == f"https://toothseg.dev/problems/{code}", err
    assert err["status"] == 422 and err["title"] == title, err
    assert "\n" not in err["detail"] and all(w in err["detail"] for w in words), err
    assert job["result"] is None


def check_results(c: httpx.Client, job: dict[str, Any], pair: Any) -> dict[str, Any]:
    """GLB (nodes tooth_NN and gum), JSON (registration, teeth) and STL zip of a succeeded
    reconstruction, each as its job summary says; returns the JSON."""
    jid, res = job["id"], job["result"]
    fdi = res["fdi"]
    assert len(fdi) == 3 and all(11 <= n <= 28 for n in fdi), res  # the CT's upper teeth
    assert res["frame"] == "optical" and res["jaw"] == "upper" and res["watertight"] is True
    base = f"/v1/reconstructions/{jid}/result"
    assert job["links"]["result_stl_zip"] == f"{base}?format=stl-zip"
    identity = {"Accept-Encoding": "identity"}
    raw: dict[str, bytes] = {}
    for fmt, media in (
        ("glb", "model/gltf-binary"),
        ("json", "application/json"),
        ("stl-zip", "application/zip"),
    ):
        r = c.get(base, params={"format": fmt}, headers=identity)
        assert r.status_code == 200 and r.headers["content-type"] == media, r.text
        sha = res["files"][fmt]["sha256"]
        assert hashlib.sha256(r.content).hexdigest() == sha == r.headers["etag"].strip('"')
        again = c.get(
            base, params={"format": fmt}, headers={"If-None-Match": f'"{sha}"', **identity}
        )
        assert again.status_code == 304
        # the same file at /v1/jobs/{id}/result
        assert c.get(f"/v1/jobs/{jid}/result", params={"format": fmt}).content == r.content
        raw[fmt] = r.content
    # GLB in the optical frame: one closed tooth per FDI number, the gum and the CT's bone
    scene = trimesh.load(io.BytesIO(raw["glb"]), file_type="glb", process=False)
    want = sorted([f"tooth_{n:02d}" for n in fdi] + ["gum", "bone"])
    assert sorted(scene.graph.nodes_geometry) == want
    scan = cKDTree(pair.vertices)
    for node in scene.graph.nodes_geometry:
        _, geom = scene.graph[node]
        mesh = scene.geometry[geom]
        on_scan = scan.query(np.asarray(mesh.vertices))[0] < 1e-4
        if node == "gum":  # the rest of the scan, as it is
            assert on_scan.all() and len(mesh.vertices) > 1000
        elif node == "bone":  # the CT's, moved into the scan's frame: around the teeth
            assert not on_scan.any() and len(mesh.faces) > 1000
        else:  # a closed tooth whose crown is the scan's own vertices, its root the CT's
            assert mesh.is_watertight and mesh.volume > 20.0, node
            assert 0.2 < on_scan.mean() < 1.0, (node, on_scan.mean())
    # the JSON: the registration (close to the phantom's true pose) and the teeth
    doc = json.loads(raw["json"])
    ReconstructionResultDocument.model_validate(doc)  # the schema the OpenAPI document names
    reg = doc["registration"]
    m = np.array(reg["matrix"])
    assert m.shape == (4, 4) and np.allclose(m[3], [0, 0, 0, 1])
    assert reg == res["registration"]
    assert 0.8 < reg["inlier_fraction"] <= 1.0 and 0.0 < reg["rms_mm"] < 0.3, reg
    ct_points = (pair.vertices - pair.matrix[:3, 3]) @ np.linalg.inv(pair.matrix[:3, :3]).T
    err = registration_errors(m, pair.matrix, ct_points)
    assert err["rms_mm"] < 0.3 and err["scale_pct"] < 1.0, err
    assert abs(reg["scale"] - pair.scale) < 0.01
    assert [t["fdi"] for t in doc["teeth"]] == fdi
    for t in doc["teeth"]:
        assert t["watertight"] is True and t["volume_mm3"] > 20.0, t
        assert 5.0 < t["root_length_mm"] < 25.0 and 3.0 < t["crown_height_mm"] < 15.0, t
        assert len(t["axis_origin"]) == 3
        assert abs(np.linalg.norm(t["axis_direction"]) - 1.0) < 1e-3
    assert set(STAGES) | {"total"} <= set(doc["timings_ms"])
    assert set(STAGES) <= set(job["timings_ms"])
    # the STL zip: one closed tooth per FDI number
    with zipfile.ZipFile(io.BytesIO(raw["stl-zip"])) as z:
        assert sorted(z.namelist()) == [f"tooth_{n:02d}.stl" for n in fdi]
        for name in z.namelist():
            stl = trimesh.load(io.BytesIO(z.read(name)), file_type="stl")
            assert stl.is_watertight, name
    return doc


def test_reconstructions_end_to_end_embedded(files: dict[str, Any], tmp_path: Path) -> None:
    pair = files["pair"]
    srv = ServerProcess(
        {
            "TOOTHSEG_DATA_DIR": tmp_path / "data",
            "TOOTHSEG_MODEL_PATH": model_for_tests(tmp_path),
            "TOOTHSEG_WORKERS": 1,
            "TOOTHSEG_AUTH_ENABLED": "true",
            "TOOTHSEG_API_KEYS": f"{hash_api_key(KEY_A)},{hash_api_key(KEY_B)}",
        },
        tmp_path / "server.log",
    )
    srv.start()
    try:
        with client(srv.url, KEY_A) as a, client(srv.url, KEY_B) as b:
            # 1. a volume and an optical upload
            up = submit(a, files["ct"], files["scan"])
            assert up.status_code == 202, up.text
            jid = up.json()["id"]
            assert up.headers["location"] == f"/v1/reconstructions/{jid}"
            job, stages, progress = poll(a, f"/v1/reconstructions/{jid}")
            assert job["state"] == "succeeded", (job, srv.log())
            # progress went through the reconstruction's stages, in order, never backwards
            stages = [s for s in stages if s != "starting"]  # (the claim's stage)
            assert len(stages) >= 2 and all(s in STAGES for s in stages), stages
            assert [STAGES.index(s) for s in stages] == sorted(STAGES.index(s) for s in stages)
            assert progress == sorted(progress) and progress[-1] == 1.0, progress
            assert job["optical"]["n_vertices"] == len(pair.vertices)
            first = check_results(a, job, pair)

            # tenancy: the other key sees nothing of it
            for r in (
                b.get(f"/v1/reconstructions/{jid}"),
                b.get(f"/v1/reconstructions/{jid}/result", params={"format": "glb"}),
                b.delete(f"/v1/reconstructions/{jid}"),
                b.get(f"/v1/jobs/{jid}"),
            ):
                problem(r, 404, "job-not-found")
            problem(httpx.get(f"{srv.url}/v1/reconstructions/{jid}"), 401, "unauthorized")

            # 2. the scan of a succeeded segmentation job (with landmarks for the start)
            with open(files["scan"], "rb") as fh:
                seg = a.post("/v1/jobs", files={"file": ("scan.ply", fh)}).json()
            with open(files["scan"], "rb") as fh:
                seg_json = a.post(
                    "/v1/jobs", files={"file": ("scan.ply", fh)}, data={"formats": "json"}
                ).json()
            for s in (seg, seg_json):
                assert poll(a, f"/v1/jobs/{s['id']}")[0]["state"] == "succeeded", srv.log()
            # another key's segmentation job is answered as an unknown id is
            theirs = problem(
                submit(b, files["ct"], segmentation_job=seg["id"]), 404, "job-not-found"
            )
            unknown = problem(
                submit(b, files["ct"], segmentation_job="0" * 24), 404, "job-not-found"
            )
            assert theirs["detail"].replace(seg["id"], "?") == unknown["detail"].replace(
                "0" * 24, "?"
            )
            doc = problem(
                submit(a, files["ct"], segmentation_job=seg_json["id"]),
                409,
                "format-not-requested",
            )
            assert "glb" in doc["detail"]
            idx = np.random.default_rng(0).choice(len(pair.vertices), 4, replace=False)
            opt = pair.vertices[idx]
            ct = (opt - pair.matrix[:3, 3]) @ np.linalg.inv(pair.matrix[:3, :3]).T
            pairs = [
                {"ct": c.tolist(), "optical": o.tolist()} for c, o in zip(ct, opt, strict=True)
            ]
            job2 = done(
                a,
                submit(
                    a,
                    files["ct"],
                    segmentation_job=seg["id"],
                    landmarks=json.dumps({"pairs": pairs}),
                    jaw="upper",
                ),
            )
            assert job2["state"] == "succeeded", (job2, srv.log())
            assert job2["optical"]["segmentation_job"] == seg["id"]
            assert job2["optical"]["format"] == "glb" and job2["jaw"] == "upper"
            second = check_results(a, job2, pair)
            assert second["registration"]["method"].startswith("landmarks")
            assert not first["registration"]["method"].startswith("landmarks")
            assert [t["fdi"] for t in second["teeth"]] == [t["fdi"] for t in first["teeth"]]
            assert np.allclose(
                second["registration"]["matrix"], first["registration"]["matrix"], atol=0.05
            )

            # 3. failures fail the job with the library's problem, in one line
            failed_with(
                done(a, submit(a, files["empty"], files["scan"])), "no-teeth", "NoTeethError"
            )
            failed_with(
                done(a, submit(a, files["ct"], files["lower"])),
                "registration-failed",
                "RegistrationError",
                "do not match",
                "crown points",
            )
            failed_with(
                done(a, submit(a, files["ct"], files["lower"], jaw="lower")),
                "no-teeth",
                "NoTeethError",
                "lower",
            )
            kinds = [
                j["kind"] for j in a.get("/v1/jobs", params={"state": "failed"}).json()["items"]
            ]
            assert kinds == ["reconstruction"] * 3

            # 4. cancel while running: stops at the next stage boundary, leaves no result
            run = submit(a, files["ct"], files["scan"]).json()["id"]
            deadline = time.monotonic() + 60
            while (
                a.get(f"/v1/reconstructions/{run}").json()["state"] == "queued"
                and time.monotonic() < deadline
            ):
                time.sleep(0.02)
            r = a.delete(f"/v1/reconstructions/{run}")
            assert r.status_code == 202 and r.json()["cancel_requested"] is True, r.text
            canceled, _, _ = poll(a, f"/v1/reconstructions/{run}")
            assert canceled["state"] == "canceled", canceled
            assert not list((tmp_path / "data" / "jobs" / run).glob("result.*"))

            # 5. DELETE of a finished one removes it and its files
            assert (tmp_path / "data" / "jobs" / jid / "result.stl.zip").exists()
            assert a.delete(f"/v1/reconstructions/{jid}").status_code == 204
            problem(a.get(f"/v1/reconstructions/{jid}"), 404, "job-not-found")
            assert not (tmp_path / "data" / "jobs" / jid).exists()
    finally:
        srv.stop()


@pytest.mark.redis
def test_reconstruction_through_celery_and_its_ttl(files: dict[str, Any], tmp_path: Path) -> None:
    """Scale-out: the API alone (no pool) on Redis, a real Celery worker completes the teeth;
    the finished job and its files are deleted once its TTL is over."""
    redis_or_skip(13)
    cfg = {
        "TOOTHSEG_BROKER_URL": "redis://127.0.0.1:6379/13",
        "TOOTHSEG_REDIS_PREFIX": f"tsrecon-{uuid.uuid4().hex[:8]}:",
        "TOOTHSEG_DATA_DIR": tmp_path / "data",
        "TOOTHSEG_MODEL_PATH": model_for_tests(tmp_path),
        "TOOTHSEG_WORKER_HEARTBEAT_S": 0.5,
        "TOOTHSEG_WORKER_DEAD_AFTER_S": 5,
        "TOOTHSEG_RESULT_TTL_S": 15,
        "TOOTHSEG_SWEEP_INTERVAL_S": 0.5,
    }
    api = ServerProcess(cfg, tmp_path / "api.log")
    worker = CeleryWorkerProcess(cfg, tmp_path / "worker.log", name=f"recon-{uuid.uuid4().hex[:6]}")
    try:
        api.start(wait_ready=False)
        worker.start()
        with client(api.url) as c:
            job = done(c, submit(c, files["ct"], files["scan"], formats="glb,stl-zip"))
            assert job["state"] == "succeeded", (job, worker.log())
            assert sorted(job["result"]["files"]) == ["glb", "stl-zip"]
            problem(
                c.get(f"/v1/reconstructions/{job['id']}/result?format=json"),
                404,
                "format-not-requested",
            )
            glb = c.get(f"/v1/reconstructions/{job['id']}/result?format=glb").content
            scene = trimesh.load(io.BytesIO(glb), file_type="glb", process=False)
            assert {"gum", "bone"} <= set(scene.graph.nodes_geometry)
            assert len(scene.graph.nodes_geometry) == job["result"]["n_teeth"] + 2 == 5
            folder = tmp_path / "data" / "jobs" / job["id"]
            assert (folder / "result.stl.zip").exists()
            assert not list(folder.glob("scan.*")) and not list(folder.glob("optical.*"))
            # TTL: gone once it expires
            deadline = time.monotonic() + 40
            while (
                c.get(f"/v1/reconstructions/{job['id']}").status_code == 200
                and time.monotonic() < deadline
            ):
                time.sleep(0.2)
            problem(c.get(f"/v1/reconstructions/{job['id']}"), 404, "job-not-found")
            deadline = time.monotonic() + 10
            while folder.exists() and time.monotonic() < deadline:
                time.sleep(0.2)
            assert not folder.exists()
    finally:
        worker.stop()
        api.stop()
