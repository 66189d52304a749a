"""``POST /v1/ct`` in-process (``TestClient``, no workers: jobs are stored and stay queued):
the upload's checks from the volume header, the parameters, cancel while queued, tenancy.
The end-to-end run (a worker reconstructs the teeth) is test_api_ct.py."""

from __future__ import annotations

import gzip
import io
import zipfile
from collections.abc import Iterator
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
from fastapi.testclient import TestClient

from toothseg.ct.phantom import make_phantom
from toothseg.io.volume import Volume, write_dicom_series, write_nifti, write_nrrd
from toothseg_jobs.job import JobRecord
from toothseg_jobs.settings import ServiceSettings
from toothseg_service.app import create_app
from toothseg_service.auth import Principal
from toothseg_service.routes.common import require_key

PROBLEM = "application/problem+json"
ALL_FDI = [q * 10 + i for q in (1, 2, 3, 4) for i in range(1, 9)]


@pytest.fixture(scope="module")
def volumes(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One small phantom in every accepted format."""
    ph = make_phantom(
        spacing=(0.5, 0.5, 0.5),
        missing=[c for c in ALL_FDI if c not in (31, 41)],
        jaws=("lower",),
        seed=7,
        supersample=1,
    )
    d = tmp_path_factory.mktemp("ctvol")
    write_nifti(ph.volume, d / "p.nii.gz")
    write_nifti(ph.volume, d / "p.nii")
    write_nrrd(ph.volume, d / "p.nrrd")
    write_dicom_series(ph.volume, d / "dcm")
    with zipfile.ZipFile(d / "p.zip", "w") as zf:
        for f in sorted((d / "dcm").iterdir()):
            zf.write(f, f"series/{f.name}")
    return {
        "nii.gz": d / "p.nii.gz",
        "nii": d / "p.nii",
        "nrrd": d / "p.nrrd",
        "zip": d / "p.zip",
        "shape": ph.volume.data.shape,  # type: ignore[dict-item]
    }


@pytest.fixture()
def client(tmp_path: Path) -> Iterator[TestClient]:
    settings = ServiceSettings(
        data_dir=tmp_path / "data", auth_enabled=False, workers=1, max_volume_voxels=2_000_000
    )
    app = create_app(settings, start_workers=False)
    with TestClient(app) as c:
        yield c
    app.dependency_overrides.clear()


def _post(c: TestClient, name: str, data: bytes, **fields: str):  # noqa: ANN202 - httpx.Response
    return c.post(
        "/v1/ct", files={"file": (name, io.BytesIO(data), "application/octet-stream")}, data=fields
    )


def _problem(r, status: int, code: str) -> dict:  # noqa: ANN001 - httpx.Response
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM), r.headers
    doc = r.json()
    assert doc["type"] == f"https://toothseg.dev/problems/{code}", doc
    assert doc["status"] == status and doc["detail"]
    return doc


@pytest.mark.parametrize("fmt", ["nii.gz", "nii", "nrrd", "zip"])
def test_every_volume_format_is_queued_with_its_header_grid(
    client: TestClient, volumes: dict[str, Path], fmt: str
) -> None:
    r = _post(client, f"cbct.{fmt}", volumes[fmt].read_bytes())
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["kind"] == "ct" and job["state"] == "queued" and job["jaw"] == "both"
    assert r.headers["Location"].endswith(f"/v1/ct/{job['id']}")
    shape = list(volumes["shape"])  # type: ignore[call-overload]
    assert job["input"]["shape"] == shape
    assert job["input"]["n_voxels"] == int(np.prod(shape))
    assert job["input"]["format"] == {"zip": "dicom", "nrrd": "nrrd"}.get(fmt, "nifti")
    assert job["input"]["n_faces"] is None
    assert job["links"] == {"self": f"/v1/ct/{job['id']}", "job": f"/v1/jobs/{job['id']}"}
    # the same job at /v1/jobs/{id}; the stored document is a valid job record
    assert client.get(f"/v1/jobs/{job['id']}").json()["kind"] == "ct"
    stored = client.app.state.ctx.store.get(job["id"])  # type: ignore[attr-defined]
    JobRecord.model_validate(stored)
    assert stored["scan_file"].endswith(f"scan.{fmt}")


def test_parameters_are_validated(client: TestClient, volumes: dict[str, Path]) -> None:
    data = volumes["nii.gz"].read_bytes()
    r = _post(client, "a.nii.gz", data, jaw="lower", threshold_hu="1400")
    assert r.status_code == 202, r.text
    assert r.json()["jaw"] == "lower" and r.json()["threshold_hu"] == 1400.0
    doc = _problem(_post(client, "a.nii.gz", data, jaw="auto"), 422, "validation-error")
    assert doc["errors"][0]["loc"] == ["body", "jaw"]
    for bad in ("warm", "nan", "99999"):
        doc = _problem(_post(client, "a.nii.gz", data, threshold_hu=bad), 422, "validation-error")
        assert doc["errors"][0]["loc"] == ["body", "threshold_hu"], doc
    doc = _problem(_post(client, "a.nii.gz", data, missing_teeth="18"), 422, "validation-error")
    assert "missing_teeth" in doc["detail"] and "threshold_hu" in doc["detail"]
    _problem(_post(client, "a.nii.gz", data, formats="stl"), 422, "validation-error")


def test_bad_uploads_are_refused_from_the_header(
    client: TestClient, volumes: dict[str, Path], tmp_path: Path
) -> None:
    nii = volumes["nii.gz"].read_bytes()
    _problem(_post(client, "scan.stl", nii), 415, "unsupported-format")
    _problem(_post(client, "notes.nii.gz", b"hello, not a volume " * 20), 422, "volume-format")
    _problem(_post(client, "a.nii", nii), 422, "volume-format")  # gzip content, .nii name
    _problem(_post(client, "a.zip", nii), 422, "volume-format")
    _problem(_post(client, "a.nii.gz", b""), 422, "volume-format")
    raw = volumes["nii"].read_bytes()
    _problem(_post(client, "a.nii", raw[: len(raw) // 2]), 422, "volume-format")  # truncated
    # a member escaping the folder, and a zip bomb: refused from the zip's directory alone
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("../../etc/cron.d/x", b"x")
    doc = _problem(_post(client, "series.zip", buf.getvalue()), 422, "unsafe-archive")
    assert "escapes" in doc["detail"] and "series.zip" in doc["detail"]
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("slice0001.dcm", b"\0" * (8 << 20))
    doc = _problem(_post(client, "bomb.zip", buf.getvalue()), 422, "unsafe-archive")
    assert "zip bomb" in doc["detail"]
    # a NIfTI header declaring 100^3 voxels (over this server's 2M) with a tiny body
    big = nib.Nifti1Image(np.zeros((2, 2, 2), np.int16), np.diag([0.3, 0.3, 0.3, 1.0]))
    big.header.set_data_shape((100, 200, 300))
    hdr = gzip.compress(big.header.binaryblock + b"\0" * 4)
    doc = _problem(_post(client, "huge.nii.gz", hdr), 422, "volume-too-large")
    assert "6000000 voxels" in doc["detail"] and "huge.nii.gz" in doc["detail"]
    # a 2-D image
    flat = tmp_path / "flat.nii.gz"
    write_nifti(Volume(np.zeros((40, 40, 1), np.float32), np.diag([0.4, 0.4, 0.4, 1.0])), flat)
    _problem(_post(client, "flat.nii.gz", flat.read_bytes()), 422, "volume-not-3d")
    # an NRRD header whose data lies in another file (it could name any path on the server)
    detached = (
        b"NRRD0004\ntype: short\ndimension: 3\nsizes: 10 10 10\nencoding: raw\n"
        b"data file: /etc/passwd\n\n"
    )
    _problem(_post(client, "d.nrrd", detached), 422, "volume-format")
    # nothing was queued, no upload is left behind
    assert client.get("/v1/jobs").json()["items"] == []
    data_dir = client.app.state.ctx.storage.root  # type: ignore[attr-defined]
    assert list((data_dir / "tmp").iterdir()) == []


def test_cancel_a_queued_ct_job_and_kind_scoped_routes(
    client: TestClient, volumes: dict[str, Path]
) -> None:
    job = _post(client, "a.nrrd", volumes["nrrd"].read_bytes()).json()
    r = client.get(f"/v1/ct/{job['id']}/result?format=glb")
    _problem(r, 409, "job-not-finished")
    for _ in range(2):  # idempotent
        r = client.delete(f"/v1/ct/{job['id']}")
        assert r.status_code == 200 and r.json()["state"] == "canceled", r.text
    assert client.get(f"/v1/ct/{job['id']}").json()["state"] == "canceled"
    _problem(client.get(f"/v1/ct/{job['id']}/result"), 409, "job-has-no-result")
    # a segmentation job is not found under /v1/ct
    scan = Path(__file__).resolve().parents[2] / "examples" / "lower_jaw.ply"
    seg = client.post("/v1/jobs", files={"file": (scan.name, scan.read_bytes())}).json()
    _problem(client.get(f"/v1/ct/{seg['id']}"), 404, "job-not-found")
    _problem(client.delete(f"/v1/ct/{seg['id']}"), 404, "job-not-found")
    assert client.get(f"/v1/jobs/{seg['id']}").json()["state"] == "queued"


def test_tenants_see_only_their_own_ct_jobs(client: TestClient, volumes: dict[str, Path]) -> None:
    client.app.dependency_overrides[require_key] = lambda: Principal("tenant-a")  # type: ignore[attr-defined]
    jid = _post(client, "a.nii.gz", volumes["nii.gz"].read_bytes()).json()["id"]
    client.app.dependency_overrides[require_key] = lambda: Principal("tenant-b")  # type: ignore[attr-defined]
    for r in (
        client.get(f"/v1/ct/{jid}"),
        client.get(f"/v1/ct/{jid}/result?format=json"),
        client.delete(f"/v1/ct/{jid}"),
        client.get(f"/v1/jobs/{jid}"),
    ):
        _problem(r, 404, "job-not-found")
    client.app.dependency_overrides[require_key] = lambda: Principal("tenant-a")  # type: ignore[attr-defined]
    assert client.get(f"/v1/ct/{jid}").json()["state"] == "queued"


def test_volume_body_limit_is_its_own_setting(tmp_path: Path, volumes: dict[str, Path]) -> None:
    settings = ServiceSettings(
        data_dir=tmp_path / "d", workers=1, max_upload_bytes=4096, max_volume_upload_bytes=8192
    )
    with TestClient(create_app(settings, start_workers=False)) as c:
        r = _post(c, "a.nii.gz", volumes["nii.gz"].read_bytes())
        doc = _problem(r, 413, "payload-too-large")
        assert doc["max_body_bytes"] == 8192
        # a mesh upload keeps the mesh limit
        doc = _problem(
            c.post("/v1/jobs", files={"file": ("a.stl", b"x" * 5000)}), 413, "payload-too-large"
        )
        assert doc["max_body_bytes"] == 4096


def test_idempotency_key_covers_the_ct_parameters(
    client: TestClient, volumes: dict[str, Path]
) -> None:
    data = volumes["nii.gz"].read_bytes()

    def post(**fields: str):  # noqa: ANN202 - httpx.Response
        return client.post(
            "/v1/ct",
            files={"file": ("a.nii.gz", io.BytesIO(data))},
            data=fields,
            headers={"Idempotency-Key": "cbct-0001"},
        )

    first = post(threshold_hu="1400")
    assert first.status_code == 202, first.text
    again = post(threshold_hu="1400")
    assert again.status_code == 202 and again.headers["idempotent-replayed"] == "true"
    assert again.json()["id"] == first.json()["id"]
    _problem(post(threshold_hu="1500"), 422, "idempotency-key-reused")
    assert len(client.get("/v1/jobs").json()["items"]) == 1
