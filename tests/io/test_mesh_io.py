"""Round trips of every supported format through :func:`toothseg.io.mesh_io.load_mesh`."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from toothseg.io.mesh_io import SUPPORTED_FORMATS, load_mesh, sniff_format

# a small mesh with an unreferenced vertex (4), a degenerate face and a duplicate face
V = np.array(
    [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.5], [9, 9, 9], [2, 0.5, 1], [0.25, 0.125, 3]],
    dtype=np.float64,
)
F = np.array([[3, 1, 2], [0, 1, 2], [1, 3, 5], [0, 0, 1], [3, 1, 2], [6, 0, 5]], dtype=np.int64)


def _tm() -> trimesh.Trimesh:
    return trimesh.Trimesh(V, F, process=False)


def _ascii_stl(v: np.ndarray, f: np.ndarray) -> bytes:
    lines = ["solid test"]
    for tri in f:
        lines.append(" facet normal 0 0 0\n  outer loop")
        lines += [f"   vertex {float(x)!r} {float(y)!r} {float(z)!r}" for x, y, z in v[tri]]
        lines.append("  endloop\n endfacet")
    lines.append("endsolid test")
    return ("\n".join(lines) + "\n").encode()


def _off(v: np.ndarray, f: np.ndarray) -> bytes:
    out = ["OFF", "# comment", f"{len(v)} {len(f)} 0"]
    out += [" ".join(repr(float(x)) for x in row) for row in v]
    out += ["3 " + " ".join(str(i) for i in row) for row in f]
    return ("\n".join(out) + "\n").encode()


def _expected_stl(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First-occurrence numbering of the corner stream, written out by hand."""
    seen: dict[tuple[float, ...], int] = {}
    faces = []
    for tri in f:
        row = []
        for corner in v[tri]:
            key = tuple(float(x) for x in corner)
            row.append(seen.setdefault(key, len(seen)))
        faces.append(row)
    return np.array(list(seen)), np.array(faces)


@pytest.mark.parametrize("encoding", ["binary", "ascii"])
def test_ply_round_trip_keeps_order(tmp_path, encoding):
    p = tmp_path / "m.ply"
    p.write_bytes(trimesh.exchange.ply.export_ply(_tm(), encoding=encoding))
    m = load_mesh(p)
    assert m.source_format == "ply"
    np.testing.assert_array_equal(m.faces, F)
    np.testing.assert_allclose(m.vertices, V, rtol=0, atol=1e-6)
    assert m.vertices.dtype == np.float64 and m.faces.dtype == np.int64


@pytest.mark.parametrize("fmt", ["obj", "glb"])
def test_trimesh_export_round_trip_keeps_order(tmp_path, fmt):
    p = tmp_path / f"m.{fmt}"
    data = _tm().export(file_type=fmt)
    p.write_bytes(data.encode() if isinstance(data, str) else data)
    m = load_mesh(p)
    np.testing.assert_array_equal(m.faces, F)
    np.testing.assert_allclose(m.vertices, V, atol=1e-6)
    assert m.n_vertices == len(V)  # unreferenced vertex kept


def test_off_round_trip(tmp_path):
    p = tmp_path / "m.off"
    p.write_bytes(_off(V, F))
    m = load_mesh(p)
    np.testing.assert_array_equal(m.faces, F)
    np.testing.assert_array_equal(m.vertices, V)


@pytest.mark.parametrize("kind", ["binary", "ascii"])
def test_stl_first_occurrence_rule(tmp_path, kind):
    p = tmp_path / "m.stl"
    if kind == "binary":
        p.write_bytes(trimesh.exchange.stl.export_stl(_tm()))
    else:
        p.write_bytes(_ascii_stl(V, F))
    m = load_mesh(p)
    ev, ef = _expected_stl(V.astype(np.float32).astype(np.float64), F)
    np.testing.assert_array_equal(m.faces, ef)
    np.testing.assert_allclose(m.vertices, ev, atol=1e-6)
    assert m.n_vertices == 6  # unreferenced vertex 4 cannot exist in STL
    assert "first occurrence" in m.vertex_order
    # geometry of every face is unchanged
    np.testing.assert_allclose(m.vertices[m.faces], V[F], atol=1e-6)


def test_obj_polygons_negative_indices_and_texture_refs():
    text = (
        b"# test\nmtllib a.mtl\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 1\n"
        b"usemtl x\nf 1/1 2/2 3/1 4/2\no second\nf -1 -3 -2\nf 2//1 3//1 1//1\n"
    )
    m = load_mesh(text, file_type="obj")
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3], [3, 1, 2], [1, 2, 0]])
    assert "fan-triangulated" in m.vertex_order


def test_off_mixed_polygons_stay_in_place():
    data = b"OFF\n5 3 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n2 2 0\n4 0 1 2 3\n3 1 4 2\n3 0 1 4\n"
    m = load_mesh(data, file_type="off")
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3], [1, 4, 2], [0, 1, 4]])


def test_ply_mixed_polygons_stay_in_place():
    data = (
        b"ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nproperty float y\n"
        b"property float z\nelement face 3\nproperty list uchar int vertex_indices\nend_header\n"
        b"0 0 0\n1 0 0\n1 1 0\n0 1 0\n2 2 0\n3 1 4 2\n4 0 1 2 3\n3 0 1 4\n"
    )
    m = load_mesh(data)
    np.testing.assert_array_equal(m.faces, [[1, 4, 2], [0, 1, 2], [0, 2, 3], [0, 1, 4]])


@pytest.mark.parametrize("fmt", SUPPORTED_FORMATS)
def test_bytes_input_sniffed_and_explicit(fmt):
    if fmt == "stl":
        data = trimesh.exchange.stl.export_stl(_tm())
    elif fmt == "off":
        data = _off(V, F)
    elif fmt == "vtp":  # the same mesh, written by VTK (tests/data/vtp/make_vtp.py)
        data = (
            Path(__file__).resolve().parents[1] / "data" / "vtp" / "default_writer.vtp"
        ).read_bytes()
    else:
        d = _tm().export(file_type=fmt)
        data = d.encode() if isinstance(d, str) else d
    assert sniff_format(data) == fmt
    a = load_mesh(data)
    b = load_mesh(data, file_type="." + fmt.upper())
    assert a.source_format == b.source_format == fmt
    np.testing.assert_array_equal(a.faces, b.faces)
    np.testing.assert_allclose(a.vertices[a.faces], V[F], atol=1e-6)


def test_real_scan_matches_trimesh(iosseg_dir):
    p = iosseg_dir / "007_U.ply"
    m = load_mesh(p)
    ref = trimesh.load(p, process=False, maintain_order=True)
    np.testing.assert_array_equal(m.faces, ref.faces)
    np.testing.assert_array_equal(m.vertices, ref.vertices)
    assert m.n_faces == 16000
