"""``POST /v1/reconstructions`` in-process (``TestClient``, no workers: jobs are stored and
stay queued): the optical scan (an upload part or a segmentation job's id, exactly one),
the landmarks, the parameters, tenancy, idempotency and cancel while queued.  The
end-to-end runs (a worker completes the teeth) are test_api_reconstructions.py."""

from __future__ import annotations

import io
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from recon_pairs import write_pair_files

from toothseg_jobs.job import JobRecord
from toothseg_jobs.settings import ServiceSettings
from toothseg_service.app import create_app
from toothseg_service.auth import Principal
from toothseg_service.routes.common import require_key

PROBLEM = "application/problem+json"
LANDMARKS = {
    "pairs": [{"ct": [float(i), 1.0, 2.0], "optical": [3.0, float(i), 4.0]} for i in range(3)]
}


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    return write_pair_files(tmp_path_factory.mktemp("recon"))


@pytest.fixture()
def client(tmp_path: Path) -> Iterator[TestClient]:
    settings = ServiceSettings(data_dir=tmp_path / "data", auth_enabled=False, workers=1)
    app = create_app(settings, start_workers=False)
    with TestClient(app) as c:
        yield c
    app.dependency_overrides.clear()


def _as(c: TestClient, tenant: str) -> None:
    c.app.dependency_overrides[require_key] = lambda: Principal(tenant)  # type: ignore[attr-defined]


def _post(
    c: TestClient,
    files: dict[str, Any],
    optical: bytes | None = None,
    optical_name: str = "scan.ply",
    headers: dict[str, str] | None = None,
    **fields: str,
):  # noqa: ANN202 - httpx.Response
    parts: dict[str, Any] = {"file": ("ct.nii.gz", io.BytesIO(files["ct"].read_bytes()))}
    if optical is not None:
        parts["optical"] = (optical_name, io.BytesIO(optical), "application/octet-stream")
    return c.post("/v1/reconstructions", files=parts, data=fields, headers=headers)


def _problem(r, status: int, code: str) -> dict:  # noqa: ANN001 - httpx.Response
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM), r.headers
    doc = r.json()
    assert doc["type"] == f"https://toothseg.dev/problems/{code}", doc
    assert doc["status"] == status and doc["detail"] and doc["title"]
    return doc


def _stored(c: TestClient, jid: str) -> dict[str, Any]:
    job = c.app.state.ctx.store.get(jid)  # type: ignore[attr-defined]
    assert job is not None
    return dict(job)


def test_a_volume_and_an_optical_upload_are_queued(
    client: TestClient, files: dict[str, Any]
) -> None:
    scan = files["scan"].read_bytes()
    r = _post(client, files, scan, jaw="upper", landmarks=json.dumps(LANDMARKS))
    assert r.status_code == 202, r.text
    job = r.json()
    jid = job["id"]
    assert job["kind"] == "reconstruction" and job["state"] == "queued"
    assert job["jaw"] == "upper" and job["formats"] == ["json", "glb", "stl-zip"]
    assert r.headers["Location"].endswith(f"/v1/reconstructions/{jid}")
    assert job["links"] == {"self": f"/v1/reconstructions/{jid}", "job": f"/v1/jobs/{jid}"}
    assert job["input"]["format"] == "nifti"
    assert job["input"]["shape"] == list(files["pair"].ct.volume.data.shape)
    opt = job["optical"]
    assert opt["filename"] == "scan.ply" and opt["format"] == "ply"
    assert opt["bytes"] == len(scan) and opt["n_faces"] == len(files["pair"].faces)
    assert opt["segmentation_job"] is None
    assert job["landmarks"] == LANDMARKS["pairs"]
    # the stored document: a valid job record; both files in the job's folder
    stored = _stored(client, jid)
    JobRecord.model_validate(stored)
    root = client.app.state.ctx.storage.root  # type: ignore[attr-defined]
    assert stored["optical_file"] == f"jobs/{jid}/optical.ply"
    assert (root / stored["optical_file"]).read_bytes() == scan
    assert (root / stored["scan_file"]).read_bytes() == files["ct"].read_bytes()
    assert "optical_file" not in client.get(f"/v1/jobs/{jid}").json()
    # the same job at /v1/jobs/{id} and /v1/reconstructions/{id}; not under /v1/ct
    assert client.get(f"/v1/jobs/{jid}").json()["kind"] == "reconstruction"
    assert client.get(f"/v1/reconstructions/{jid}").json()["id"] == jid
    _problem(client.get(f"/v1/ct/{jid}"), 404, "job-not-found")
    _problem(
        client.get(f"/v1/reconstructions/{jid}/result?format=stl-zip"), 409, "job-not-finished"
    )
    # only the formats asked for
    r = _post(client, files, scan, formats="stl-zip,json")
    assert r.status_code == 202 and r.json()["formats"] == ["stl-zip", "json"], r.text
    _problem(_post(client, files, scan, formats="obj"), 422, "validation-error")


def test_exactly_one_optical_scan(client: TestClient, files: dict[str, Any]) -> None:
    scan = files["scan"].read_bytes()
    doc = _problem(_post(client, files), 422, "validation-error")
    assert "exactly one optical scan" in doc["detail"] and "neither" in doc["detail"]
    doc = _problem(_post(client, files, scan, segmentation_job="0" * 24), 422, "validation-error")
    assert "exactly one optical scan" in doc["detail"] and "both" in doc["detail"]
    # the scan as a plain form field is not a file part
    r = client.post(
        "/v1/reconstructions",
        files={"file": ("ct.nii.gz", io.BytesIO(files["ct"].read_bytes()))},
        data={"optical": "solid x\nendsolid x\n"},
    )
    assert "file part 'optical'" in _problem(r, 422, "validation-error")["detail"]
    # a second optical part, an unknown file part
    r = client.post(
        "/v1/reconstructions",
        files=[
            ("file", ("ct.nii.gz", io.BytesIO(files["ct"].read_bytes()))),
            ("optical", ("a.ply", io.BytesIO(scan))),
            ("optical", ("b.ply", io.BytesIO(scan))),
        ],
    )
    assert "more than one 'optical'" in _problem(r, 422, "validation-error")["detail"]
    r = client.post(
        "/v1/reconstructions",
        files={
            "file": ("ct.nii.gz", io.BytesIO(files["ct"].read_bytes())),
            "scan": ("a.ply", io.BytesIO(scan)),
        },
    )
    assert "unexpected file part 'scan'" in _problem(r, 422, "validation-error")["detail"]
    assert client.get("/v1/jobs").json()["items"] == []
    root = client.app.state.ctx.storage.root  # type: ignore[attr-defined]
    assert list((root / "tmp").iterdir()) == []


@pytest.mark.parametrize(
    ("landmarks", "words"),
    [
        ("{not json", "not JSON"),
        (json.dumps({"pairs": LANDMARKS["pairs"][:2]}), "at least 3 pairs"),
        (json.dumps({"pairs": [{"ct": [1, 2], "optical": [1, 2]}] * 3}), "3-D points"),
        (json.dumps({"points": []}), "not a JSON list of CT/optical point pairs"),
        (json.dumps([[[0, 0, 0], [1, 1, "x"]]] * 3), "not a JSON list"),
        (json.dumps({"pairs": [{"ct": [0, 0, 1e999], "optical": [0, 0, 0]}] * 3}), "finite"),
        ('{"pairs": [{"ct": [1' + "0" * 400 + ', 0, 0], "optical": [0, 0, 0]}]}', "pairs"),
        ("[" * 4000 + "]" * 4000, "not JSON"),
    ],
)
def test_bad_landmarks_are_refused(
    client: TestClient, files: dict[str, Any], landmarks: str, words: str
) -> None:
    r = _post(client, files, files["scan"].read_bytes(), landmarks=landmarks)
    doc = _problem(r, 422, "validation-error")
    assert words in doc["detail"] and doc["detail"].startswith("landmarks"), doc
    assert doc["errors"][0]["loc"] == ["body", "landmarks"]
    assert client.get("/v1/jobs").json()["items"] == []


def test_fields_and_the_optical_scan_are_checked(client: TestClient, files: dict[str, Any]) -> None:
    scan = files["scan"].read_bytes()
    doc = _problem(_post(client, files, scan, jaw="both"), 422, "validation-error")
    assert doc["errors"][0]["loc"] == ["body", "jaw"]
    doc = _problem(_post(client, files, scan, threshold_hu="1400"), 422, "validation-error")
    assert "threshold_hu" in doc["detail"] and "segmentation_job" in doc["detail"]
    _problem(_post(client, files, scan, optical_name="scan.docx"), 415, "unsupported-format")
    _problem(_post(client, files, b"ply\nformat nonsense\n" * 20), 422, "mesh-format")
    _problem(_post(client, files, b""), 422, "mesh-format")
    # the volume keeps its own checks
    r = client.post(
        "/v1/reconstructions",
        files={"file": ("ct.nii.gz", b"not a volume" * 40), "optical": ("s.ply", scan)},
    )
    _problem(r, 422, "volume-format")
    assert client.get("/v1/jobs").json()["items"] == []


def test_the_face_limit_applies_to_the_optical_scan(tmp_path: Path, files: dict[str, Any]) -> None:
    n_faces = len(files["pair"].faces)
    settings = ServiceSettings(data_dir=tmp_path / "d", workers=1, max_faces=n_faces - 1)
    with TestClient(create_app(settings, start_workers=False)) as c:
        doc = _problem(_post(c, files, files["scan"].read_bytes()), 422, "mesh-too-large")
        assert str(n_faces - 1) in doc["detail"]


def test_a_segmentation_job_as_the_optical_scan(client: TestClient, files: dict[str, Any]) -> None:
    """It must have succeeded; another tenant's id is answered exactly as an unknown one."""
    _as(client, "tenant-a")
    scan = files["scan"].read_bytes()
    seg = client.post("/v1/jobs", files={"file": ("scan.ply", scan)}).json()
    sid = seg["id"]
    doc = _problem(_post(client, files, segmentation_job=sid), 409, "job-not-finished")
    assert doc["state"] == "queued" and sid in doc["detail"]
    # the same id from another tenant, and an unknown id: the same 404
    _as(client, "tenant-b")
    other = _problem(_post(client, files, segmentation_job=sid), 404, "job-not-found")
    _as(client, "tenant-a")
    unknown = _problem(_post(client, files, segmentation_job="f" * 24), 404, "job-not-found")
    assert other["detail"].replace(sid, "ID") == unknown["detail"].replace("f" * 24, "ID")
    assert set(other) == set(unknown)
    # a CT job's id is not a segmentation job
    ct = client.post("/v1/ct", files={"file": ("ct.nii.gz", files["ct"].read_bytes())}).json()
    _problem(_post(client, files, segmentation_job=ct["id"]), 404, "job-not-found")
    # a canceled segmentation job has no scan
    assert client.delete(f"/v1/jobs/{sid}").json()["state"] == "canceled"
    doc = _problem(_post(client, files, segmentation_job=sid), 409, "job-has-no-result")
    assert doc["state"] == "canceled"
    # (a succeeded one, with and without its GLB: test_api_reconstructions.py)


def test_tenancy_cancel_and_idempotency(client: TestClient, files: dict[str, Any]) -> None:
    scan = files["scan"].read_bytes()
    _as(client, "tenant-a")
    key = {"Idempotency-Key": "recon-0001"}
    first = _post(client, files, scan, headers=key)
    assert first.status_code == 202, first.text
    jid = first.json()["id"]
    again = _post(client, files, scan, headers=key)
    assert again.status_code == 202 and again.headers["idempotent-replayed"] == "true"
    assert again.json()["id"] == jid
    _problem(_post(client, files, scan, headers=key, jaw="lower"), 422, "idempotency-key-reused")
    _problem(
        _post(client, files, scan[:-3] + b"\0\0\0", headers=key), 422, "idempotency-key-reused"
    )
    _as(client, "tenant-b")
    for r in (
        client.get(f"/v1/reconstructions/{jid}"),
        client.get(f"/v1/reconstructions/{jid}/result?format=glb"),
        client.delete(f"/v1/reconstructions/{jid}"),
        client.get(f"/v1/jobs/{jid}"),
    ):
        _problem(r, 404, "job-not-found")
    _as(client, "tenant-a")
    for _ in range(2):  # idempotent
        r = client.delete(f"/v1/reconstructions/{jid}")
        assert r.status_code == 200 and r.json()["state"] == "canceled", r.text
    _problem(client.get(f"/v1/reconstructions/{jid}/result"), 409, "job-has-no-result")
    # both files are gone with the cancel
    root = client.app.state.ctx.storage.root  # type: ignore[attr-defined]
    assert list((root / "jobs" / jid).iterdir()) == []
    assert np.isclose(client.get(f"/v1/jobs/{jid}").json()["progress"], 0.0)
