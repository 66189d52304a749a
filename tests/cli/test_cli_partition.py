"""``toothseg partition``: the to_dict() document on good clicks, one readable line on bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from meshes import gap_point

from toothseg.eval.synthetic import SyntheticJaw, make_jaw
from toothseg_service.testing import write_scan

ROOT = Path(__file__).resolve().parents[2]
N_FACES, SEED = 8000, 4
KEYS = {
    "boundary",
    "vertices",
    "fdi",
    "elapsed_ms",
    "level",
    "refined_lingual",
    "confidence",
    "checks_failed",
}


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "toothseg.cli", "partition", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
        env={"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT)},
    )


def xyz(p: list[float]) -> str:
    return ",".join(f"{c:.5f}" for c in p)


@pytest.fixture(scope="module")
def jaw() -> SyntheticJaw:
    # teeth 3x of this jaw lie at negative x: their clicks must parse as points, not options
    return make_jaw(jaw="lower", n_faces=N_FACES, seed=SEED)


@pytest.fixture(scope="module")
def scan(jaw: SyntheticJaw, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_scan(tmp_path_factory.mktemp("cli") / "lower.ply", n_faces=N_FACES, seed=SEED)


def assert_one_line(proc: subprocess.CompletedProcess, *words: str) -> str:
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("toothseg: error: ") and "Traceback" not in proc.stderr
    for w in words:
        assert w in lines[0], lines[0]
    assert proc.stdout == ""
    return lines[0]


def check_tooth(doc: dict, jaw: SyntheticJaw, tooth: int) -> None:
    assert set(doc) == KEYS
    ids = np.asarray(doc["vertices"])
    assert ids.size > 20 and ids.min() >= 0 and ids.max() < len(jaw.mesh.vertices)
    assert (jaw.labels[ids] == tooth).mean() > 0.6
    loop = np.asarray(doc["boundary"])
    assert loop.ndim == 2 and loop.shape[1] == 3 and len(loop) >= 6


def test_stdout_is_the_partition_document(scan: Path, jaw: SyntheticJaw) -> None:
    a, b = gap_point(jaw, 34, 35), gap_point(jaw, 35, 36)
    proc = run_cli(str(scan), "--points", xyz(a), xyz(b))
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    check_tooth(doc, jaw, 35)
    assert doc["fdi"] in (0, 35)  # 0 only where this install has no model
    assert doc["refined_lingual"] is False


def test_output_file_no_auto_and_negative_coordinates(
    scan: Path, jaw: SyntheticJaw, tmp_path: Path
) -> None:
    a, b = gap_point(jaw, 32, 33), gap_point(jaw, 33, 34)
    assert a[0] < 0 and b[0] < 0
    out = tmp_path / "tooth.json"
    proc = run_cli(str(scan), "--points", xyz(a), xyz(b), "-o", str(out), "--no-auto")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(out.read_text())
    check_tooth(doc, jaw, 33)
    assert doc["fdi"] == 0  # no automatic labels, no suggestion
    assert str(out) in proc.stdout
    # the same clicks written as --points=A --points=B give the same tooth
    proc = run_cli(str(scan), f"--points={xyz(a)}", f"--points={xyz(b)}", "--no-auto")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["vertices"] == doc["vertices"]


def test_bad_input_is_one_line(scan: Path, jaw: SyntheticJaw, tmp_path: Path) -> None:
    a, b = xyz(gap_point(jaw, 45, 44)), xyz(gap_point(jaw, 44, 43))
    far = xyz(gap_point(jaw, 42, 41))
    assert_one_line(run_cli(str(scan), "--points", "1,2", b), "'1,2'", "x,y,z")
    assert_one_line(run_cli(str(scan), "--points", "a,b,c", b), "'a,b,c'")
    assert_one_line(run_cli(str(scan), "--points", "nan,0,0", b), "finite")
    assert_one_line(run_cli(str(scan), "--points", a), "exactly two", "got 1")
    assert_one_line(run_cli(str(scan), "--points", a, b, a), "exactly two", "got 3")
    assert_one_line(run_cli(str(scan)), "--points")
    assert_one_line(run_cli("--points", a, b), "scan")
    assert_one_line(run_cli(str(scan), "--points", a, b, "--frobnicate"), "--frobnicate")
    assert_one_line(run_cli(str(scan), "--points", a, far, "--no-auto"), "apart")
    assert_one_line(run_cli(str(scan), "--points", a, "100,100,100", "--no-auto"), "off the mesh")
    assert_one_line(run_cli(str(tmp_path / "missing.ply"), "--points", a, b), "missing.ply")
    junk = tmp_path / "junk.stl"
    junk.write_bytes(b"")
    assert_one_line(run_cli(str(junk), "--points", a, b))
    assert_one_line(run_cli(str(scan), "--points", a, b, "--inside", "1,2"), "--inside", "'1,2'")
    assert_one_line(
        run_cli(str(scan), "--points", a, b, "--no-auto", "--outside", "100,100,100"),
        "outside",
        "off the mesh",
    )
    assert_one_line(run_cli(str(scan), "--points", a, b, "--inside", a, "--outside", b), "not both")
    assert_one_line(run_cli(str(scan), "--points", a, b, "-o", str(tmp_path / "out.txt")), ".json")
    assert not (tmp_path / "out.txt").exists()


def test_third_click_inside_or_outside(scan: Path, jaw: SyntheticJaw) -> None:
    """--inside / --outside take one x,y,z (negative coordinates too) and the tooth honours it."""
    a, b = xyz(gap_point(jaw, 35, 34)), xyz(gap_point(jaw, 34, 33))
    tv = np.flatnonzero(jaw.labels == 34)
    top = jaw.mesh.vertices[tv[np.argmax(jaw.mesh.vertices[tv] @ np.asarray(jaw.occlusal))]]
    assert top[0] < 0  # a negative coordinate after --inside
    proc = run_cli(str(scan), "--points", a, b, "--no-auto", "--inside", xyz(list(top)))
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    check_tooth(doc, jaw, 34)
    assert int(tv[np.argmax(jaw.mesh.vertices[tv] @ np.asarray(jaw.occlusal))]) in set(
        doc["vertices"]
    )
    assert 0.0 <= doc["confidence"] <= 1.0 and isinstance(doc["checks_failed"], list)
    nb = np.flatnonzero(jaw.labels == 33)
    far = jaw.mesh.vertices[nb[np.argmax(jaw.mesh.vertices[nb] @ np.asarray(jaw.occlusal))]]
    proc = run_cli(str(scan), "--points", a, b, "--no-auto", "--outside", xyz(list(far)))
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    check_tooth(doc, jaw, 34)
    assert int(nb[np.argmax(jaw.mesh.vertices[nb] @ np.asarray(jaw.occlusal))]) not in set(
        doc["vertices"]
    )
