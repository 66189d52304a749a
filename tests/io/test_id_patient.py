"""``id_patient`` is the same from the API (the upload's file name) as from the CLI,
and a VTP upload gives the same document as the PLY it was written from.

A real embedded server (uvicorn subprocess, worker process, real pipeline) over HTTP on
127.0.0.1, against ``python -m toothseg segment`` on the same file with the same model.
"""

from __future__ import annotations

import json
import subprocess
import sys

import httpx
import pytest

from toothseg.export import patient_id
from toothseg_service.testing import ServerProcess, model_for_tests, poll, upload, write_scan


def test_patient_id_is_the_file_stem():
    assert patient_id("/scans/p042_lower.ply") == "p042_lower"
    assert patient_id("C:\\scans\\p042_lower.STL") == "p042_lower"
    assert patient_id("p042.lower.obj") == "p042.lower"
    assert patient_id("") == "" and patient_id(None) == ""


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory):
    d = tmp_path_factory.mktemp("id_patient")
    model = model_for_tests(d)
    srv = ServerProcess(
        {"TOOTHSEG_DATA_DIR": d / "data", "TOOTHSEG_MODEL_PATH": model, "TOOTHSEG_WORKERS": 1},
        d / "server.log",
    )
    srv.start()
    yield srv, model, d
    srv.stop()


def test_api_and_cli_write_the_same_id_patient(setup):
    srv, model, d = setup
    scan = write_scan(d / "p042_lower.ply", n_faces=6000, seed=4)
    with httpx.Client(base_url=srv.url, timeout=30.0) as client:
        r = upload(client, scan, jaw="lower")
        assert r.status_code == 202, r.text
        job = poll(client, r.json()["id"], timeout_s=120)
        assert job["state"] == "succeeded", job
        api = client.get(f"/v1/jobs/{job['id']}/result", params={"format": "json"}).json()
        # a browser may send a Windows path as the file name: only its base name counts
        r = upload(client, scan, jaw="lower", filename="C:\\exports\\p042_lower.ply")
        assert r.status_code == 202, r.text
        job2 = poll(client, r.json()["id"], timeout_s=120)
        api2 = client.get(f"/v1/jobs/{job2['id']}/result", params={"format": "json"}).json()
        # the same scan as VTP goes through the API too, with the same labels and id_patient
        from test_mesh_io_vtp import _ascii_vtp

        from toothseg.io.mesh_io import load_mesh

        mesh = load_mesh(scan)
        vtp = d / "p042_lower.vtp"
        vtp.write_bytes(_ascii_vtp(mesh.vertices, mesh.faces))
        r = upload(client, vtp, jaw="lower")
        assert r.status_code == 202, r.text
        job3 = poll(client, r.json()["id"], timeout_s=120)
        assert job3["state"] == "succeeded" and job3["input"]["format"] == "vtp", job3
        api3 = client.get(f"/v1/jobs/{job3['id']}/result", params={"format": "json"}).json()
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "toothseg",
            "segment",
            str(scan),
            "--jaw",
            "lower",
            "--model",
            str(model),
            "-o",
            "-",
            "-q",
        ],
        capture_output=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr.decode()
    cli = json.loads(proc.stdout)
    assert cli["id_patient"] == "p042_lower"
    assert api["id_patient"] == cli["id_patient"] == api2["id_patient"] == api3["id_patient"]
    assert api["labels"] == cli["labels"] == api3["labels"]  # and the same labels
