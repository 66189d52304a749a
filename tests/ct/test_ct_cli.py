"""``toothseg ct``: GLB and JSON on good input, one readable line and status 2 on bad input."""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import trimesh

from toothseg.ct.phantom import ALL_FDI, make_phantom
from toothseg.io.volume import Volume, write_dicom_series, write_nifti


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "toothseg.cli", *args], capture_output=True, text=True, timeout=300
    )


@pytest.fixture(scope="module")
def small_phantom(tmp_path_factory) -> Path:
    # four lower incisors and canines of one side pair: 31 32 41 42
    keep = {31, 32, 41, 42}
    ph = make_phantom(
        spacing=(0.5, 0.5, 0.5),
        missing=tuple(c for c in ALL_FDI if c not in keep),
        jaws=("lower",),
        seed=7,
        supersample=1,
    )
    path = tmp_path_factory.mktemp("ct") / "p.nii.gz"
    write_nifti(ph.volume, path)
    return path


def test_ct_writes_glb_and_json(small_phantom: Path, tmp_path: Path):
    out, js = tmp_path / "t.glb", tmp_path / "t.json"
    proc = run_cli("ct", str(small_phantom), "-o", str(out), "--json", str(js), "--jaw", "lower")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(js.read_text())
    assert doc["frame"] == "RAS"
    assert sorted(t["fdi"] for t in doc["teeth"]) == [31, 32, 41, 42]
    scene = trimesh.load(out, file_type="glb")
    assert sorted(scene.graph.nodes_geometry) == ["tooth_31", "tooth_32", "tooth_41", "tooth_42"]
    assert "4 teeth" in proc.stderr


def _one_line_error(proc: subprocess.CompletedProcess, needle: str) -> None:
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("toothseg: error: "), proc.stderr
    assert needle in lines[0]
    assert "Traceback" not in proc.stderr


def test_ct_bad_inputs_one_line(tmp_path: Path):
    vol = Volume(np.zeros((10, 10, 6), np.float32), np.diag([0.4, 0.4, 0.4, 1.0]))
    d = tmp_path / "series"
    files = write_dicom_series(vol, d)
    files[2].unlink()
    _one_line_error(run_cli("ct", str(d)), "missing slices")
    zp = tmp_path / "evil.zip"
    with zipfile.ZipFile(zp, "w") as zf:
        zf.writestr("../../etc/x.dcm", b"x")
    _one_line_error(run_cli("ct", str(zp)), "escapes")
    write_nifti(vol, tmp_path / "big.nii.gz")
    _one_line_error(
        run_cli("ct", str(tmp_path / "big.nii.gz"), "--max-voxels", "100"), "exceed the limit"
    )
