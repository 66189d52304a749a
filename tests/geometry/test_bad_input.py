"""Every kind of bad input raises its specific ToothSegError subclass with a one-line message."""

from __future__ import annotations

import struct

import numpy as np
import pytest
import trimesh
from test_repair import bumpy_grid  # tests/geometry/ is on sys.path (pytest rootdir-less import)

from toothseg.errors import (
    InvalidMeshError,
    MeshFormatError,
    MeshTooLargeError,
    NotAJawError,
    UnitMismatchError,
    UnsupportedFormatError,
)
from toothseg.geometry.repair import repair_topology
from toothseg.geometry.validate import validate_scan
from toothseg.io.mesh_io import load_mesh
from toothseg.types import Mesh


def _raises(cls, fn, *args, **kw):
    with pytest.raises(cls) as info:
        fn(*args, **kw)
    assert type(info.value) is cls, f"{type(info.value).__name__} instead of {cls.__name__}"
    msg = str(info.value)
    assert msg and "\n" not in msg
    return msg


def _box_ply(encoding="binary") -> bytes:
    return trimesh.exchange.ply.export_ply(trimesh.creation.box(), encoding=encoding)


def _ply_ascii(vertex_lines: str, face_lines: str, nv: int, nf: int) -> bytes:
    head = (
        f"ply\nformat ascii 1.0\nelement vertex {nv}\nproperty float x\nproperty float y\n"
        f"property float z\nelement face {nf}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    return (head + vertex_lines + face_lines).encode()


TRI = "0 0 0\n1 0 0\n0 1 0\n"


@pytest.mark.parametrize("ext", ["stl", "ply", "obj", "off", "glb"])
def test_empty_file(tmp_path, ext):
    p = tmp_path / f"e.{ext}"
    p.write_bytes(b"")
    assert "empty" in _raises(MeshFormatError, load_mesh, p)


def test_empty_bytes():
    _raises(MeshFormatError, load_mesh, b"", file_type="stl")


def test_truncated_binary_stl():
    data = trimesh.exchange.stl.export_stl(trimesh.creation.box())
    msg = _raises(MeshFormatError, load_mesh, data[:-17], file_type="stl")
    assert "truncated" in msg and "12 triangles" in msg
    _raises(MeshFormatError, load_mesh, data[:50], file_type="stl")


@pytest.mark.parametrize("cut", [5, 60, 150])
def test_truncated_binary_ply(cut):
    data = _box_ply()
    assert "truncated" in _raises(MeshFormatError, load_mesh, data[:-cut], file_type="ply")


def test_truncated_ascii_ply_and_off():
    assert "truncated" in _raises(MeshFormatError, load_mesh, _box_ply("ascii")[:-30])
    off = b"OFF\n3 2 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"
    assert "truncated" in _raises(MeshFormatError, load_mesh, off, file_type="off")


def test_wrong_magic(tmp_path):
    p = tmp_path / "x.ply"
    p.write_bytes(b"\x01\x02garbage that is not a mesh" * 10)
    assert "magic" in _raises(MeshFormatError, load_mesh, p)
    g = tmp_path / "x.glb"
    g.write_bytes(b"GLTF" + bytes(40))
    _raises(MeshFormatError, load_mesh, g)


def test_content_does_not_match_extension(tmp_path):
    p = tmp_path / "scan.stl"
    p.write_bytes(_box_ply())
    assert "looks like PLY" in _raises(MeshFormatError, load_mesh, p)


def test_unknown_extension_and_type(tmp_path):
    p = tmp_path / "scan.xyz"
    p.write_bytes(_box_ply())
    assert ".xyz" in _raises(UnsupportedFormatError, load_mesh, p)
    _raises(UnsupportedFormatError, load_mesh, _box_ply(), file_type="3mf")
    _raises(UnsupportedFormatError, load_mesh, b"\x00\x01\x02 random bytes" * 5)


@pytest.mark.parametrize("bad", ["nan", "inf", "-inf"])
def test_non_finite_coordinates(bad):
    data = _ply_ascii(f"0 0 0\n1 {bad} 0\n0 1 0\n", "3 0 1 2\n", 3, 1)
    assert "NaN or infinite" in _raises(InvalidMeshError, load_mesh, data)
    obj = f"v 0 0 0\nv 1 0 {bad}\nv 0 1 0\nf 1 2 3\n".encode()
    _raises(InvalidMeshError, load_mesh, obj, file_type="obj")


def test_non_finite_stl():
    v = np.array([[0, 0, 0], [1, 0, np.nan], [0, 1, 0]], np.float32)
    data = (
        bytes(80) + struct.pack("<I", 1) + np.zeros(3, np.float32).tobytes() + v.tobytes() + b"\0\0"
    )
    _raises(InvalidMeshError, load_mesh, data, file_type="stl")


def test_out_of_range_and_negative_indices():
    assert "out of range" in _raises(
        InvalidMeshError, load_mesh, _ply_ascii(TRI, "3 0 1 7\n", 3, 1)
    )
    assert "negative" in _raises(InvalidMeshError, load_mesh, _ply_ascii(TRI, "3 0 -1 2\n", 3, 1))
    off_bad = b"OFF\n3 1 0\n" + TRI.encode() + b"3 0 1 3\n"
    _raises(InvalidMeshError, load_mesh, off_bad, file_type="off")
    obj_bad = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n"
    _raises(InvalidMeshError, load_mesh, obj_bad, file_type="obj")
    obj_neg = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 -7\n"
    _raises(InvalidMeshError, load_mesh, obj_neg, file_type="obj")


def test_point_cloud():
    data = (
        b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        b"property float z\nend_header\n" + TRI.encode()
    )
    assert "point cloud" in _raises(InvalidMeshError, load_mesh, data)
    assert "point cloud" in _raises(
        InvalidMeshError, load_mesh, b"v 0 0 0\nv 1 1 1\n", file_type="obj"
    )


def test_too_many_faces(tmp_path):
    box = trimesh.creation.box()
    for fmt in ["stl", "ply", "obj", "off", "glb"]:
        d = box.export(file_type=fmt)
        data = d.encode() if isinstance(d, str) else d
        msg = _raises(MeshTooLargeError, load_mesh, data, file_type=fmt, max_faces=11)
        assert "max_faces=11" in msg
        assert load_mesh(data, file_type=fmt, max_faces=12).n_faces == 12


def _sphere() -> Mesh:
    s = trimesh.creation.icosphere(subdivisions=4, radius=30.0)
    return Mesh(np.asarray(s.vertices), np.asarray(s.faces))


def test_closed_sphere_rejected():
    assert "closed surface" in _raises(NotAJawError, validate_scan, _sphere())
    assert "closed surface" in _raises(NotAJawError, repair_topology, _sphere())


def test_flat_plane_and_hemisphere_rejected():
    v, f = bumpy_grid(n_bumps=0)
    _raises(NotAJawError, validate_scan, Mesh(v, f))
    s = _sphere()
    keep = s.vertices[s.faces].mean(axis=1)[:, 2] > 0
    _raises(NotAJawError, validate_scan, Mesh(s.vertices, s.faces[keep]))
    cyl = trimesh.creation.cylinder(radius=25, height=40, sections=64)
    cv, cf = trimesh.remesh.subdivide_to_size(cyl.vertices, cyl.faces, 2.0)
    side = np.abs(cv[cf].mean(axis=1)[:, 2]) < 19.9
    _raises(NotAJawError, validate_scan, Mesh(np.asarray(cv), np.asarray(cf)[side]))


def test_too_few_faces_and_too_small():
    v, f = bumpy_grid(nx=12, ny=10)
    assert "faces" in _raises(NotAJawError, validate_scan, Mesh(v, f))
    v, f = bumpy_grid(nx=30, ny=21, size=(12.0, 8.0), n_bumps=2)  # 14 mm across, 0.4 mm edges
    assert "mm across" in _raises(NotAJawError, validate_scan, Mesh(v, f))


def test_bumpy_surface_accepted():
    v, f = bumpy_grid()
    validate_scan(Mesh(v, f))


def test_metres_and_inches_synthetic():
    v, f = bumpy_grid()
    assert "metres" in _raises(UnitMismatchError, validate_scan, Mesh(v / 1000.0, f))
    assert "inches" in _raises(UnitMismatchError, validate_scan, Mesh(v / 25.4, f))
    assert "micrometres" in _raises(UnitMismatchError, validate_scan, Mesh(v * 1000.0, f))


def test_metres_real_scan(iosseg_dir):
    m = load_mesh(iosseg_dir / "007_L.ply")
    validate_scan(m)
    assert "multiply by 1000" in _raises(
        UnitMismatchError, validate_scan, Mesh(m.vertices / 1000.0, m.faces)
    )
    _raises(UnitMismatchError, validate_scan, Mesh(m.vertices / 25.4, m.faces))
