"""The OpenAPI document through a real client generator: ``openapi-python-client`` makes a
package from ``openapi/openapi.json`` and that package runs a whole job against the live
embedded server (hand-chosen operation names, the typed result document, Problem errors).

The generator lives in its own virtual environment, ``.venv-openapi-client`` (``.ci/run``
makes it: ``pip install openapi-python-client==0.29.1``), or wherever
``TOOTHSEG_OPENAPI_PYTHON_CLIENT`` points.  Without it the test skips, except under
``CI=true``, where it fails.
"""

from __future__ import annotations

import importlib
import io
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from toothseg_service.openapi_export import DEFAULT
from toothseg_service.testing import ServerProcess, model_for_tests, write_scan

ROOT = Path(__file__).resolve().parents[2]


def _generator() -> str:
    candidates = [
        os.environ.get("TOOTHSEG_OPENAPI_PYTHON_CLIENT", ""),
        str(ROOT / ".venv-openapi-client" / "bin" / "openapi-python-client"),
        shutil.which("openapi-python-client") or "",
    ]
    for c in candidates:
        if c and Path(c).exists():
            return c
    msg = (
        "openapi-python-client is not installed: python3 -m venv .venv-openapi-client && "
        ".venv-openapi-client/bin/pip install openapi-python-client==0.29.1"
    )
    if os.environ.get("CI") == "true":
        pytest.fail(msg)
    pytest.skip(msg)


def test_generated_client_runs_a_job(tmp_path: Path) -> None:
    exe = _generator()
    out = tmp_path / "gen"
    env = {
        **os.environ,
        "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
    }
    proc = subprocess.run(
        [exe, "generate", "--path", str(DEFAULT), "--meta", "none", "--output-path", str(out)],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "Warning" not in proc.stdout + proc.stderr, proc.stdout + proc.stderr
    names = {p.stem for p in (out / "api" / "jobs").glob("*.py")} - {"__init__"}
    assert names == {"submit_job", "get_job", "get_job_result", "list_jobs", "cancel_job"}
    (tmp_path / "pkg").mkdir()
    shutil.move(str(out), str(tmp_path / "pkg" / "toothseg_generated"))
    sys.path.insert(0, str(tmp_path / "pkg"))
    try:
        gen = importlib.import_module("toothseg_generated")
        submit = importlib.import_module("toothseg_generated.api.jobs.submit_job")
        get_job = importlib.import_module("toothseg_generated.api.jobs.get_job")
        get_result = importlib.import_module("toothseg_generated.api.jobs.get_job_result")
        models = importlib.import_module("toothseg_generated.models")
        types = importlib.import_module("toothseg_generated.types")

        scan = write_scan(tmp_path / "gen_scan.ply", n_faces=5000, seed=8)
        srv = ServerProcess(
            {
                "TOOTHSEG_DATA_DIR": tmp_path / "data",
                "TOOTHSEG_MODEL_PATH": model_for_tests(tmp_path),
                "TOOTHSEG_WORKERS": 1,
            },
            tmp_path / "server.log",
        ).start()
        try:
            client = gen.Client(base_url=srv.url, timeout=None)
            body = models.SubmitJobBody(
                file=types.File(
                    payload=io.BytesIO(scan.read_bytes()),
                    file_name=scan.name,
                    mime_type="application/octet-stream",
                ),
                jaw=models.SubmitJobBodyJaw.LOWER,
            )
            job = submit.sync(client=client, body=body, prefer="wait=60")
            assert isinstance(job, models.Job), job
            assert job.state == models.JobState.SUCCEEDED
            again = get_job.sync(job.id, client=client, prefer="wait=5")
            assert isinstance(again, models.Job) and again.id == job.id
            doc = get_result.sync(job.id, client=client)
            assert isinstance(doc, models.ResultDocument), doc
            assert doc.id_patient == "gen_scan" and len(doc.labels) == job.input_.n_vertices
            missing = get_job.sync("0123456789abcdef01234567", client=client)
            assert isinstance(missing, models.Problem)
            assert missing.status == 404 and missing.type_.endswith("/job-not-found")
        finally:
            srv.stop()
    finally:
        sys.path.remove(str(tmp_path / "pkg"))
        for mod in [m for m in sys.modules if m.startswith("toothseg_generated")]:
            del sys.modules[mod]
