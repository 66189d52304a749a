"""The command line: results on good input, one readable line on bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "lower_jaw.ply"


def run_cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "toothseg.cli", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=300,
    )


@pytest.mark.parametrize(
    "name,content",
    [
        ("empty.stl", b""),
        ("garbage.ply", b"not a ply file at all\x00\x01"),
        ("truncated.stl", b"\x00" * 80 + (1000).to_bytes(4, "little") + b"\x00" * 100),
        ("scan.xyz", b"1 2 3\n"),
    ],
)
def test_bad_files_give_one_line(tmp_path, name, content):
    path = tmp_path / name
    path.write_bytes(content)
    proc = run_cli("segment", str(path), "-o", str(tmp_path / "out.json"))
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("toothseg: error:")
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "out.json").exists()


def test_missing_file(tmp_path):
    proc = run_cli("segment", str(tmp_path / "nope.ply"))
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1


def test_segment_example_with_oracle_then_evaluate(tmp_path):
    if not EXAMPLE.exists():
        pytest.skip("bundled example not generated yet")
    truth = EXAMPLE.with_suffix(".json")
    out = tmp_path / "pred.json"
    proc = run_cli("segment", str(EXAMPLE), "--oracle", str(truth), "-o", str(out))
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(out.read_text())
    t = json.loads(truth.read_text())
    assert len(doc["labels"]) == len(t["labels"]) and len(doc["face_labels"]) == len(
        t["face_labels"]
    )
    assert doc["jaw"] == t["jaw"]
    proc = run_cli("evaluate", str(truth), str(out), "--json")
    assert proc.returncode == 0, proc.stderr
    scores = json.loads(proc.stdout)
    assert scores["accuracy"] > 0.97
    glb = tmp_path / "pred.glb"
    proc = run_cli("segment", str(EXAMPLE), "--oracle", str(truth), "-o", str(glb))
    assert proc.returncode == 0, proc.stderr
    assert glb.read_bytes()[:4] == b"glTF"
    assert np.unique(doc["labels"]).size > 5


@pytest.mark.parametrize(
    "hint,word",
    [
        (["--missing-teeth", "18,19"], "19"),
        (["--missing-teeth", "x"], "'x'"),
        (["--dentition", "adult"], "dentition"),
    ],
)
def test_bad_numbering_hint_gives_one_line(tmp_path, hint, word):
    if not EXAMPLE.exists():
        pytest.skip("bundled example not generated yet")
    proc = run_cli("segment", str(EXAMPLE), *hint, "-o", str(tmp_path / "out.json"))
    assert proc.returncode == 2
    err = [ln for ln in proc.stderr.strip().splitlines() if ln.startswith("toothseg: error:")]
    assert len(err) == 1 and word in err[0], proc.stderr
    assert "Traceback" not in proc.stderr and not (tmp_path / "out.json").exists()


def test_numbering_hints_are_used_and_reported(tmp_path):
    if not EXAMPLE.exists():
        pytest.skip("bundled example not generated yet")
    truth = EXAMPLE.with_suffix(".json")
    t = json.loads(truth.read_text())
    present = {int(c) for c in np.unique(t["labels"]) if c}
    absent = sorted(
        c
        for c in (31, 32, 33, 34, 35, 36, 37, 38, 41, 42, 43, 44, 45, 46, 47, 48)
        if c not in present
    )
    out = tmp_path / "pred.json"
    hint = ",".join(map(str, [*absent, 11]))  # 11: an upper tooth, warned about
    proc = run_cli(
        "segment",
        str(EXAMPLE),
        "--oracle",
        str(truth),
        "--missing-teeth",
        hint,
        "--dentition",
        "permanent",
        "-o",
        str(out),
    )
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(out.read_text())
    assert doc["numbering"]["missing_teeth"] == sorted([*absent, 11])
    assert not {int(c) for c in doc["labels"]} & set(absent)
    assert any(
        ln.startswith("toothseg: warning:") and "11" in ln for ln in proc.stderr.splitlines()
    )
    assert doc["warnings"] and "11" in doc["warnings"][0]
