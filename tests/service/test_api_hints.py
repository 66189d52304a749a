"""The FDI numbering hints (issue 12) over real HTTP: a real uvicorn subprocess with real
worker processes and the real pipeline (embedded mode, as tests/service/test_api_embedded.py)."""

from __future__ import annotations

from pathlib import Path

import httpx
import pytest

from toothseg_service.testing import ServerProcess, model_for_tests, poll, write_scan


@pytest.fixture(scope="module")
def scans(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("scans")
    return {"small": write_scan(d / "small.ply", n_faces=8000, seed=1)}


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory):
    d = tmp_path_factory.mktemp("embedded")
    srv = ServerProcess(
        {
            "TOOTHSEG_DATA_DIR": d / "data",
            "TOOTHSEG_MODEL_PATH": model_for_tests(d),
            "TOOTHSEG_WORKERS": 1,
        },
        d / "server.log",
    )
    srv.start()
    try:
        with httpx.Client(base_url=srv.url, timeout=30.0) as c:
            yield c
    finally:
        srv.stop()


def assert_problem(r: httpx.Response, status: int, code: str | None = None) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json"), r.headers
    doc = r.json()
    assert doc["status"] == status and doc["type"].startswith("https://toothseg.dev/problems/")
    if code is not None:
        assert doc["type"].endswith("/" + code), doc
    return doc


def test_numbering_hints(client: httpx.Client, scans) -> None:
    """missing_teeth / dentition on POST /v1/jobs: validated (problem+json 422), stored on the
    job, honoured, and a hint for the other jaw is reported in the result's warnings."""
    with open(scans["small"], "rb") as fh:
        body = fh.read()
    for bad, what in (({"missing_teeth": "18,99"}, "99"), ({"dentition": "adult"}, "dentition")):
        r = client.post(
            "/v1/jobs", files={"file": ("small.ply", body, "application/octet-stream")}, data=bad
        )
        doc = assert_problem(r, 422, "validation-error")
        assert what in doc["detail"]
    r = client.post(
        "/v1/jobs",
        files={"file": ("small.ply", body, "application/octet-stream")},
        data={
            "jaw": "lower",
            "missing_teeth": "38, 48,16",
            "dentition": "permanent",
            "formats": "json",
        },
    )
    assert r.status_code == 202, r.text
    assert r.json()["missing_teeth"] == [16, 38, 48] and r.json()["dentition"] == "permanent"
    job = poll(client, r.json()["id"])
    assert job["state"] == "succeeded", job
    doc = client.get(job["links"]["result_json"]).json()
    assert (
        doc["numbering"]["missing_teeth"] == [16, 38, 48]
        and doc["numbering"]["dentition"] == "permanent"
    )
    codes = {t["fdi"] for t in doc["teeth"]}
    assert codes and not codes & {38, 48}  # honoured
    # 16 is not a lower tooth: said so, not silently dropped
    assert any("16" in w for w in doc["warnings"]) and job["result"]["warnings"] == doc["warnings"]
    if doc["numbering"]["method"] == "learned":
        assert all(0.0 <= t["fdi_confidence"] <= 1.0 for t in doc["teeth"])
        assert 0.0 <= doc["numbering_confidence"] <= 1.0
