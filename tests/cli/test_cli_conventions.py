"""Command-line conventions: ``python -m toothseg``, ``-`` for stdin / stdout, progress on
stderr, early checks, usage errors, and ``serve`` without the server extra."""

from __future__ import annotations

import json
import os
import pty
import subprocess
import sys
from pathlib import Path

import pytest

from toothseg.auto.pipeline import STAGES

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "lower_jaw.ply"
TRUTH = EXAMPLE.with_suffix(".json")


def toothseg(*args: str, stdin: bytes | None = None, **kw) -> subprocess.CompletedProcess:
    """``python -m toothseg ARGS`` (the package's ``__main__``), bytes in and out."""
    return subprocess.run(
        [sys.executable, "-m", "toothseg", *args],
        input=stdin,
        capture_output=True,
        timeout=300,
        stdin=subprocess.DEVNULL if stdin is None else None,
        **kw,
    )


def test_python_dash_m_toothseg_runs_the_cli():
    proc = toothseg("--version")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.decode().strip().startswith("toothseg ")
    proc = toothseg("--help")
    assert proc.returncode == 0 and b"segment" in proc.stdout


def test_output_dash_writes_json_to_stdout_and_progress_to_stderr(tmp_path):
    proc = toothseg("segment", str(EXAMPLE), "--oracle", str(TRUTH), "-o", "-")
    assert proc.returncode == 0, proc.stderr.decode()
    doc = json.loads(proc.stdout)  # stdout holds the document and nothing else
    truth = json.loads(TRUTH.read_text())
    assert len(doc["labels"]) == len(truth["labels"]) and doc["id_patient"] == "lower_jaw"
    err = proc.stderr.decode().splitlines()
    stages = [ln.split()[1] for ln in err if ln.startswith("toothseg: ") and " done (" in ln]
    # one line per stage, in pipeline order (a 20k-face scan needs no proxy stages)
    names = [name for name, _ in STAGES if name not in ("proxy", "full_resolution")]
    assert stages == [n for n in names if n in stages] and len(stages) >= len(names) - 1
    assert "load" in stages and "labels" in stages
    assert err[-1].startswith("lower_jaw.ply:") is False and "-> stdout" in err[-1]
    assert not list(tmp_path.iterdir())


def test_scan_from_stdin_gives_the_same_labels(tmp_path):
    out = tmp_path / "from_file.json"
    proc = toothseg("segment", str(EXAMPLE), "--oracle", str(TRUTH), "-o", str(out), "--quiet")
    assert proc.returncode == 0, proc.stderr.decode()
    assert proc.stderr == b"" and proc.stdout == b""  # --quiet: nothing on the terminal
    piped = toothseg(
        "segment", "-", "--format", "ply", "--oracle", str(TRUTH), "-q", stdin=EXAMPLE.read_bytes()
    )
    assert piped.returncode == 0, piped.stderr.decode()
    assert piped.stderr == b""
    a, b = json.loads(out.read_text()), json.loads(piped.stdout)
    assert a["labels"] == b["labels"] and a["face_labels"] == b["face_labels"]
    assert b["id_patient"] == ""  # a pipe has no file name


def test_stdin_needs_format_and_content():
    proc = toothseg("segment", "-", stdin=EXAMPLE.read_bytes())
    assert proc.returncode == 2
    assert proc.stderr.decode().splitlines() == [
        "toothseg: error: reading a scan from standard input needs --format (stl, ply, "
        "obj, off, glb, vtp)"
    ]
    proc = toothseg("segment", "-", "--format", "ply", stdin=b"")
    assert (
        proc.returncode == 2
        and proc.stderr.decode().strip()
        == "toothseg: error: no scan on standard input (it was empty)"
    )
    proc = toothseg("segment", "-", "--format", "stl", stdin=EXAMPLE.read_bytes())
    lines = proc.stderr.decode().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and "looks like PLY" in lines[0]


def test_progress_bar_on_a_terminal():
    master, slave = pty.openpty()
    try:
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "toothseg",
                "segment",
                str(EXAMPLE),
                "--oracle",
                str(TRUTH),
                "-o",
                "-",
            ],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=slave,
            timeout=300,
        )
        os.close(slave)
        slave = -1
        chunks = []
        while True:
            try:
                chunk = os.read(master, 65536)
            except OSError:  # EIO once the terminal's other end is closed and drained
                break
            if not chunk:
                break
            chunks.append(chunk)
    finally:
        os.close(master)
        if slave >= 0:
            os.close(slave)
    assert proc.returncode == 0
    tty = b"".join(chunks).decode()
    assert tty.count("\r[") >= 5  # one bar, redrawn in place per stage
    assert "100% labels" in tty and " done (" not in tty
    json.loads(proc.stdout)


def test_missing_output_folder_is_reported_before_any_work(tmp_path):
    out = tmp_path / "no" / "such" / "folder" / "x.json"
    proc = toothseg("segment", str(EXAMPLE), "--oracle", str(TRUTH), "-o", str(out))
    assert proc.returncode == 2
    # one line, and no progress line: the scan was not even loaded
    assert proc.stderr.decode().splitlines() == [
        f"toothseg: error: output folder {out.parent} does not exist"
    ]
    folder = tmp_path / "out.json"
    folder.mkdir()
    proc = toothseg("segment", str(EXAMPLE), "--oracle", str(TRUTH), "-o", str(folder))
    assert proc.returncode == 2
    assert proc.stderr.decode().splitlines() == [
        f"toothseg: error: output {folder} is a folder; give a file name"
    ]
    # partition checks its output the same way, before the automatic segmentation
    proc = toothseg("partition", str(EXAMPLE), "--points", "0,0,0", "1,1,1", "-o", str(out))
    assert proc.returncode == 2
    assert proc.stderr.decode().splitlines() == [
        f"toothseg: error: output folder {out.parent} does not exist"
    ]


def test_segment_bogus_prints_the_segment_usage():
    for args in (("segment", "--bogus"), ("segment", str(EXAMPLE), "--bogus")):
        proc = toothseg(*args)
        err = proc.stderr.decode().splitlines()
        assert proc.returncode == 2
        assert err[0].startswith("usage: toothseg segment ")
        assert "--oracle" in proc.stderr.decode()  # the segment options, not the command list
        assert err[-1].startswith("toothseg: error: segment: ")
        assert (
            sum(ln.startswith("toothseg: error:") for ln in err) == 1
            and b"Traceback" not in proc.stderr
        )
    assert err[-1] == "toothseg: error: segment: unrecognized arguments: --bogus"


BLOCK_SERVER = (
    "import sys\n"
    "for name in ('fastapi', 'uvicorn', 'starlette'):\n"
    "    sys.modules[name] = None  # as if the 'server' extra were not installed\n"
    "from toothseg.cli import main\n"
    "sys.exit(main(sys.argv[1:]))\n"
)


@pytest.mark.parametrize("args", [["serve"], ["serve", "--port", "8123"]])
def test_serve_without_the_server_extra_is_one_line(args):
    proc = subprocess.run(
        [sys.executable, "-c", BLOCK_SERVER, *args], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 2
    assert proc.stderr.splitlines() == [
        "toothseg: error: 'toothseg serve' needs the 'server' extra (no module 'fastapi'): "
        "pip install 'toothseg[server]'"
    ]
    # the rest of the command line still works without the extra
    proc = subprocess.run(
        [sys.executable, "-c", BLOCK_SERVER, "--version"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0 and proc.stdout.startswith("toothseg ")


def test_reader_leaving_the_pipe_is_not_an_error():
    """``toothseg segment SCAN -o - | head -c 1``: no traceback, the status a shell expects."""
    r, w = os.pipe()
    os.close(r)  # nobody reads: the first write gets EPIPE
    try:
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "toothseg",
                "segment",
                str(EXAMPLE),
                "--oracle",
                str(TRUTH),
                "-o",
                "-",
                "-q",
            ],
            stdin=subprocess.DEVNULL,
            stdout=w,
            stderr=subprocess.PIPE,
            timeout=300,
        )
    finally:
        os.close(w)
    assert proc.returncode == 141, proc.stderr.decode()
    assert proc.stderr == b""
