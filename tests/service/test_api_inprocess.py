"""The fast layer of API tests: the real app in-process (``TestClient``), no uvicorn, no
worker processes (``start_workers=False``: jobs are stored and stay queued), with
``dependency_overrides`` for the caller's identity.  The end-to-end behaviour (workers,
results, Celery) is in the real-uvicorn tests (test_api_embedded.py, test_api_lifecycle.py)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from toothseg_jobs.settings import ServiceSettings
from toothseg_service.app import create_app
from toothseg_service.auth import Principal
from toothseg_service.routes.common import require_key

ROOT = Path(__file__).resolve().parents[2]
SCAN = ROOT / "examples" / "lower_jaw.ply"
PROBLEM = "application/problem+json"


@pytest.fixture()
def client(tmp_path: Path) -> Iterator[TestClient]:
    settings = ServiceSettings(data_dir=tmp_path / "data", auth_enabled=False, workers=1)
    app = create_app(settings, start_workers=False)
    with TestClient(app) as c:
        yield c
    app.dependency_overrides.clear()


def _upload(c: TestClient, path: Path = SCAN, **data: str):  # noqa: ANN202 - httpx.Response
    with open(path, "rb") as fh:
        return c.post(
            "/v1/jobs", files={"file": (path.name, fh, "application/octet-stream")}, data=data
        )


def test_upload_is_stored_queued_and_canceled(client: TestClient) -> None:
    r = _upload(client, jaw="lower")
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["state"] == "queued" and r.headers["Location"].endswith(f"/v1/jobs/{job['id']}")
    got = client.get(f"/v1/jobs/{job['id']}").json()
    assert got["state"] == "queued" and got["input"]["filename"] == "lower_jaw.ply"
    assert [j["id"] for j in client.get("/v1/jobs").json()["items"]] == [job["id"]]
    # DELETE of a queued job cancels it (200, idempotent); the record stays readable
    for _ in range(2):
        r = client.delete(f"/v1/jobs/{job['id']}")
        assert r.status_code == 200 and r.json()["state"] == "canceled", r.text
    assert client.get(f"/v1/jobs/{job['id']}").json()["state"] == "canceled"
    missing = client.get("/v1/jobs/0123456789abcdef01234567")
    assert missing.status_code == 404 and missing.headers["content-type"].startswith(PROBLEM)


def test_bad_form_field_is_a_validation_problem(client: TestClient) -> None:
    r = _upload(client, jaw="middle")
    assert r.status_code == 422 and r.headers["content-type"].startswith(PROBLEM)
    assert r.json()["type"] == "https://toothseg.dev/problems/validation-error"
    assert "jaw" in r.json()["detail"]


def test_unsupported_file_is_415(client: TestClient, tmp_path: Path) -> None:
    doc = tmp_path / "notes.docx"
    doc.write_bytes(b"PK\x03\x04 not a mesh")
    r = _upload(client, doc)
    assert r.status_code == 415, r.text
    assert r.headers["content-type"].startswith(PROBLEM)


def test_tenants_see_only_their_own_jobs(client: TestClient) -> None:
    """``require_key`` overridden: two callers, each sees only the job it created; an
    admin sees both."""
    ids = {}
    for tenant in ("tenant-a", "tenant-b"):
        client.app.dependency_overrides[require_key] = lambda t=tenant: Principal(t)  # type: ignore[attr-defined]
        ids[tenant] = _upload(client).json()["id"]
    client.app.dependency_overrides[require_key] = lambda: Principal("tenant-a")  # type: ignore[attr-defined]
    assert [j["id"] for j in client.get("/v1/jobs").json()["items"]] == [ids["tenant-a"]]
    other = client.get(f"/v1/jobs/{ids['tenant-b']}")
    assert other.status_code == 404  # another tenant's job does not exist for this caller
    client.app.dependency_overrides[require_key] = lambda: Principal("root", admin=True)  # type: ignore[attr-defined]
    assert {j["id"] for j in client.get("/v1/jobs").json()["items"]} == set(ids.values())


def test_embedded_app_needs_a_pool_to_start_workers(tmp_path: Path) -> None:
    """The API never imports the worker: the launcher hands it the pool."""
    settings = ServiceSettings(data_dir=tmp_path / "data", auth_enabled=False)
    with pytest.raises(ValueError, match="pool_factory"):
        create_app(settings)


def test_a_queued_job_is_a_valid_record_and_follows_the_lifecycle(client: TestClient) -> None:
    """The stored document of an upload validates as :class:`JobRecord`; the lifecycle
    refuses transitions it does not have."""
    from toothseg_jobs.job import JobRecord, check_transition

    job_id = _upload(client).json()["id"]
    stored = client.app.state.ctx.store.get(job_id)  # type: ignore[attr-defined]
    record = JobRecord.model_validate(stored)
    assert (
        record.state == "queued"
        and record.input.filename == "lower_jaw.ply"
        and record.attempts == 0
    )
    assert record.input.n_faces > 0 and len(record.input.sha256) == 64
    check_transition("queued", "running")
    check_transition("running", "queued")  # the reaper requeues a dead worker's job
    with pytest.raises(ValueError, match="cannot become"):
        check_transition("succeeded", "running")
    with pytest.raises(ValueError, match="unknown job state"):
        check_transition("queued", "done")
