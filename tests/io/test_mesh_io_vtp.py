"""VTP (VTK XML PolyData) input, and PLY with a per-face ``texcoord`` list.

The VTP files in tests/data/vtp were written by VTK's own vtkXMLPolyDataWriter
(tests/data/vtp/make_vtp.py) in each of its data modes, compressors, header types and
byte orders; expected.json holds the points and triangles the reader must return.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest

from toothseg.errors import (
    MeshFormatError,
    MeshTooLargeError,
    ToothSegError,
    UnsupportedFormatError,
)
from toothseg.io.mesh_io import SUPPORTED_FORMATS, load_mesh, sniff_format

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT / "tests" / "data" / "vtp"
EXPECTED = json.loads((DATA / "expected.json").read_text())
EXAMPLE = ROOT / "examples" / "lower_jaw.ply"


def test_vtp_is_a_supported_format():
    assert "vtp" in SUPPORTED_FORMATS


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_vtk_written_files_keep_point_and_cell_order(name):
    exp = EXPECTED[name]
    path = DATA / f"{name}.vtp"
    m = load_mesh(path)
    assert m.source_format == "vtp"
    np.testing.assert_array_equal(m.faces, np.array(exp["faces"]))
    # float32 points in most fixtures: compare at float32 precision
    np.testing.assert_allclose(m.vertices, np.array(exp["vertices"]), rtol=1e-7, atol=0)
    # the same from bytes, format sniffed from the content
    data = path.read_bytes()
    assert sniff_format(data) == "vtp"
    m2 = load_mesh(data)
    np.testing.assert_array_equal(m2.faces, m.faces)
    np.testing.assert_array_equal(m2.vertices, m.vertices)


def test_mixed_cells_document_the_order():
    m = load_mesh(DATA / "mixed_cells.vtp")
    assert "fan-triangulated" in m.vertex_order and "strips" in m.vertex_order
    # the vertex cell is not a face: 2 triangles of the quad, 2 triangles, 3 of the strip
    assert m.faces.shape == (7, 3)


def _ascii_vtp(v: np.ndarray, f: np.ndarray, pieces: int = 1) -> bytes:
    """A hand-written ASCII VTP (offsets without the leading 0, as VTK writes them)."""
    out = [
        '<?xml version="1.0"?>',
        '<VTKFile type="PolyData" version="0.1" byte_order="LittleEndian">',
        "<PolyData>",
    ]
    for _ in range(pieces):
        out.append(f'<Piece NumberOfPoints="{len(v)}" NumberOfPolys="{len(f)}">')
        out.append('<Points><DataArray type="Float64" NumberOfComponents="3" format="ascii">')
        out.append(" ".join(repr(float(x)) for x in v.ravel()))
        out.append("</DataArray></Points><Polys>")
        out.append('<DataArray type="Int32" Name="connectivity" format="ascii">')
        out.append(" ".join(str(int(i)) for i in f.ravel()))
        out.append('</DataArray><DataArray type="Int32" Name="offsets" format="ascii">')
        out.append(" ".join(str(3 * (i + 1)) for i in range(len(f))))
        out.append("</DataArray></Polys></Piece>")
    out.append("</PolyData></VTKFile>")
    return "\n".join(out).encode()


def test_real_scan_as_vtp_matches_its_ply(tmp_path):
    ply = load_mesh(EXAMPLE)
    path = tmp_path / "lower_jaw.vtp"
    path.write_bytes(_ascii_vtp(ply.vertices, ply.faces))
    m = load_mesh(path)
    assert m.vertex_order == "as in the file"
    np.testing.assert_array_equal(m.faces, ply.faces)
    np.testing.assert_array_equal(m.vertices, ply.vertices)


def test_pieces_are_concatenated_in_file_order():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    f = np.array([[0, 1, 2]])
    m = load_mesh(_ascii_vtp(v, f, pieces=2), "vtp")
    assert m.faces.tolist() == [[0, 1, 2], [3, 4, 5]]
    assert m.vertices.shape == (6, 3)
    assert "pieces concatenated" in m.vertex_order


def _damage(name: str, fn) -> bytes:
    return fn((DATA / f"{name}.vtp").read_bytes())


@pytest.mark.parametrize(
    "content,exc,words",
    [
        (
            b'<?xml version="1.0"?><VTKFile type="PolyData"><PolyData><Piece',
            MeshFormatError,
            "not well-formed",
        ),
        (
            b'<VTKFile type="UnstructuredGrid"><UnstructuredGrid/></VTKFile>',
            MeshFormatError,
            "only PolyData",
        ),
        (
            _damage("appended_raw_none32", lambda d: d[: d.rfind(b"</AppendedData>") - 40]),
            MeshFormatError,
            "truncated",
        ),
        (
            _damage(
                "appended_raw_zlib64",
                lambda d: d.replace(b"vtkZLibDataCompressor", b"vtkLZ4DataCompressor"),
            ),
            UnsupportedFormatError,
            "compressor",
        ),
        (
            _damage("ascii", lambda d: d.replace(b'NumberOfPoints="7"', b'NumberOfPoints="8"')),
            MeshFormatError,
            "8 points",
        ),
        (_damage("ascii", lambda d: d.replace(b"6 0 5", b"6 0 7")), ToothSegError, "out of range"),
        (
            _damage(
                "binary_zlib64", lambda d: d.replace(b'NumberOfPolys="6"', b'NumberOfPolys="5"')
            ),
            MeshFormatError,
            "offsets",
        ),
    ],
    ids=["bad-xml", "vtu", "truncated", "lz4", "points-count", "index-range", "cell-count"],
)
def test_bad_vtp_gives_one_line_error(tmp_path, content, exc, words):
    path = tmp_path / "bad.vtp"
    path.write_bytes(content)
    with pytest.raises(exc) as info:
        load_mesh(path)
    msg = str(info.value)
    assert words in msg and "\n" not in msg


# ----------------------------------------------------------------- PLY with texcoord


def _ply_with_face_texcoord(binary: bool) -> bytes:
    """4 vertices, 2 triangles sharing an edge whose corners have different UVs (a seam)."""
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32)
    tris = [
        ([0, 1, 2], [0.0, 0.0, 0.5, 0.0, 0.5, 0.5]),
        ([0, 2, 3], [0.6, 0.6, 0.9, 0.9, 0.6, 0.9]),
    ]
    head = (
        "ply\nformat {fmt} 1.0\ncomment TextureFile scan.png\nelement vertex 4\n"
        "property float x\nproperty float y\nproperty float z\nelement face 2\n"
        "property list uchar int vertex_indices\nproperty list uchar float texcoord\n"
        "property int texnumber\nend_header\n"
    ).format(fmt="binary_little_endian" if binary else "ascii")
    if binary:
        body = v.astype("<f4").tobytes()
        for tri, uv in tris:
            body += (
                struct.pack("<B3i", 3, *tri) + struct.pack("<B6f", 6, *uv) + struct.pack("<i", 0)
            )
        return head.encode() + body
    lines = [" ".join(repr(float(x)) for x in row) for row in v]
    lines += [f"3 {' '.join(map(str, tri))} 6 {' '.join(map(repr, uv))} 0" for tri, uv in tris]
    return (head + "\n".join(lines) + "\n").encode()


@pytest.mark.parametrize("binary", [True, False], ids=["binary", "ascii"])
def test_ply_with_per_face_texcoord_loads_unchanged(tmp_path, binary):
    path = tmp_path / "textured.ply"
    path.write_bytes(_ply_with_face_texcoord(binary))
    m = load_mesh(path)
    assert m.vertices.shape == (4, 3)
    assert m.faces.tolist() == [[0, 1, 2], [0, 2, 3]]
    np.testing.assert_array_equal(m.vertices[2], [1, 1, 0])


def _zlib_vtp(points_raw: bytes, declared: int) -> bytes:
    """An appended raw zlib VTP with one triangle whose Points block inflates from
    ``points_raw`` while its header declares ``declared`` uncompressed bytes."""
    import zlib

    def block(raw: bytes, size: int) -> bytes:
        comp = zlib.compress(raw, 9)
        return np.array([1, size, size, len(comp)], "<u8").tobytes() + comp

    arrays = [
        block(points_raw, declared),
        block(np.array([0, 1, 2], "<i8").tobytes(), 24),
        block(np.array([3], "<i8").tobytes(), 8),
    ]
    offsets = np.cumsum([0] + [len(a) for a in arrays[:-1]])
    head = (
        '<?xml version="1.0"?>\n<VTKFile type="PolyData" version="1.0" byte_order="LittleEndian" '
        'header_type="UInt64" compressor="vtkZLibDataCompressor"><PolyData>'
        '<Piece NumberOfPoints="3" NumberOfPolys="1"><Points>'
        '<DataArray type="Float64" NumberOfComponents="3" format="appended" '
        f'offset="{offsets[0]}"/>'
        "</Points><Polys>"
        f'<DataArray type="Int64" Name="connectivity" format="appended" offset="{offsets[1]}"/>'
        f'<DataArray type="Int64" Name="offsets" format="appended" offset="{offsets[2]}"/>'
        '</Polys></Piece></PolyData><AppendedData encoding="raw">_'
    ).encode()
    return head + b"".join(arrays) + b"</AppendedData></VTKFile>\n"


def test_zlib_vtp_roundtrip_helper_is_valid():
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], "<f8").tobytes()
    m = load_mesh(_zlib_vtp(pts, len(pts)), file_type="vtp")
    assert m.faces.shape == (1, 3)


def test_vtp_decompression_bomb_is_refused_without_inflating_it():
    """A 64 MB block of zeros compresses to ~64 kB. Declared honestly it is over the size a
    1000-face mesh can need; declared small, it must stop inflating at the declared size."""
    import resource

    bomb = bytes(64 << 20)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(MeshTooLargeError, match="declares"):
        load_mesh(_zlib_vtp(bomb, len(bomb)), file_type="vtp", max_faces=1000)
    with pytest.raises(MeshFormatError, match="inflates past"):
        load_mesh(_zlib_vtp(bomb, 72), file_type="vtp", max_faces=1000)
    grown_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    assert grown_mb < 48, grown_mb  # the 64 MB block itself was never materialised
