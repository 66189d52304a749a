"""Short structure-aware fuzz of every mesh parser, in CI (the long run is
benchmarks/bench_fuzz_parsers.py).

Each example takes a valid seed file (STL binary/ASCII, PLY binary/ASCII/polygons, OBJ, OFF,
GLB, VTP ASCII/binary) and applies a few mutations that hit structure: byte flips,
truncation, insertions, deletions, duplicated spans and numbers in the text replaced by
extreme ones.  Properties:

- ``toothseg.io.mesh_io.load_mesh`` returns a mesh or raises a ``ToothSegError`` (never anything
  else, never a hang);
- the upload check ``toothseg_service.sniff.inspect_upload`` returns a summary or raises a 4xx
  problem, and never counts fewer triangles than the parser then produces (else the
  ``max_faces`` limit could be fooled); VTP's header counts cells, not triangles, so there the
  worker's parse, limited to the check's count, must refuse the excess.
"""

from __future__ import annotations

import re
import signal
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from toothseg.errors import MeshFormatError, MeshTooLargeError, ToothSegError
from toothseg.io.mesh_io import load_mesh
from toothseg_jobs.problems import ProblemError
from toothseg_service.sniff import inspect_upload
from toothseg_service.testing import fuzz_seeds

SEEDS = fuzz_seeds()
MAX_FACES = 100_000
HANG_S = 10  # far above any parse of these few-kB files: only a hang trips it
_NUMBER = re.compile(rb"-?\d+(\.\d+)?")
_EXTREME = [b"0", b"-1", b"255", b"65536", b"4294967295", b"99999999999", b"1e308", b"nan", b"-0"]


@st.composite
def mutated(draw: st.DrawFn, name: str) -> bytes:
    data = bytearray(SEEDS[name])
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "truncate", "insert", "delete", "dup", "number"]))
        n = len(data)
        if n == 0:
            break
        i = draw(st.integers(0, n - 1))
        if op == "flip":
            data[i] = draw(st.integers(0, 255))
        elif op == "truncate":
            del data[i:]
        elif op == "insert":
            data[i:i] = draw(st.binary(min_size=1, max_size=16))
        elif op == "delete":
            del data[i : i + draw(st.integers(1, 64))]
        elif op == "dup":
            j = min(n, i + draw(st.integers(1, 256)))
            data[i:i] = data[i:j]
        else:
            spans = [m.span() for m in _NUMBER.finditer(bytes(data[:4096]))]
            if spans:
                a, b = spans[draw(st.integers(0, len(spans) - 1))]
                data[a:b] = draw(st.sampled_from(_EXTREME))
    return bytes(data)


def _alarm(*_: object) -> None:
    raise TimeoutError(f"a parse ran over {HANG_S} s")


def check(name: str, data: bytes, tmp: Path) -> None:
    fmt = name.split("-")[0]
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(HANG_S)
    try:
        try:
            mesh = load_mesh(data, file_type=fmt, max_faces=MAX_FACES)
        except ToothSegError:
            mesh = None
        path = tmp / f"upload.{fmt}"
        path.write_bytes(data)
        try:
            summary = inspect_upload(path, fmt, f"fuzz.{fmt}", MAX_FACES)
        except ProblemError as exc:
            assert 400 <= exc.status < 500, exc.doc
            summary = None
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    if mesh is not None and summary is not None:
        if fmt == "vtp" and summary["n_faces"] < mesh.n_faces:
            # the VTP header counts cells (a k-gon makes k - 2 triangles): the worker's parse,
            # limited to what the upload check counted, must refuse the excess
            with pytest.raises(MeshTooLargeError):
                load_mesh(data, file_type=fmt, max_faces=summary["n_faces"])
        else:
            assert summary["n_faces"] >= mesh.n_faces, (summary, mesh.n_faces)


def test_seeds_parse_and_are_counted_exactly(tmp_path: Path) -> None:
    for name, data in SEEDS.items():
        fmt = name.split("-")[0]
        mesh = load_mesh(data, file_type=fmt)
        (tmp_path / f"s.{fmt}").write_bytes(data)
        summary = inspect_upload(tmp_path / f"s.{fmt}", fmt, name, MAX_FACES)
        assert summary["n_faces"] == mesh.n_faces > 0, name
        if summary["n_vertices"] is not None and fmt != "glb":
            assert summary["n_vertices"] == mesh.n_vertices, name


@pytest.mark.parametrize("name", sorted(SEEDS))
def test_fuzz_parser(name: str, tmp_path_factory: pytest.TempPathFactory) -> None:
    tmp = tmp_path_factory.mktemp(f"fuzz-{name}")

    @settings(
        max_examples=200,
        deadline=None,
        database=None,
        derandomize=True,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )
    @given(data=mutated(name))
    def run(data: bytes) -> None:
        check(name, data, tmp)

    run()


def _glb_with_json(data: bytes, edit: Callable[[dict[str, Any]], None]) -> bytes:
    import json
    import struct

    n = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20 : 20 + n])
    edit(doc)
    text = json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    rest = data[20 + n :]
    body = struct.pack("<II", len(text), 0x4E4F534A) + text + rest
    return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body


@pytest.mark.parametrize("bad", [-1, True, 1.0, "0", 99])
def test_glb_accessor_index_must_be_a_glTF_index(bad: object, tmp_path: Path) -> None:
    """The long fuzz run found ``"indices": -1``: Python's negative index made the upload
    check count the POSITION accessor (14 triangles) while the parser made 42."""

    def edit(doc: dict[str, Any]) -> None:
        doc["meshes"][0]["primitives"][0]["indices"] = bad

    data = _glb_with_json(SEEDS["glb-tri"], edit)
    with pytest.raises(MeshFormatError, match="malformed"):
        load_mesh(data, file_type="glb")
    (tmp_path / "bad.glb").write_bytes(data)
    with pytest.raises(ProblemError) as info:
        inspect_upload(tmp_path / "bad.glb", "glb", "bad.glb", MAX_FACES)
    assert info.value.status == 422


def test_glb_helper_keeps_a_valid_file_valid() -> None:
    data = _glb_with_json(SEEDS["glb-tri"], lambda doc: None)
    assert load_mesh(data, file_type="glb").n_faces == load_mesh(SEEDS["glb-tri"], "glb").n_faces
