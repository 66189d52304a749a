"""PLY (ASCII and binary) through trimesh's low-level reader, in file order."""

from __future__ import annotations

import io
import re
import struct

import numpy as np

from toothseg.errors import (
    InvalidMeshError,
    MeshFormatError,
)
from toothseg.io._common import (
    _AS_IN_FILE,
    _check_face_budget,
    _fan_triangulate,
    _finalize,
    _import_trimesh,
    _one_line,
)
from toothseg.types import Mesh

_PLY_ELEMENT = re.compile(rb"^element\s+(\S+)\s+(\d+)\s*$", re.MULTILINE)


def _ply_header(data: bytes) -> tuple[dict[str, int], bytes]:
    if not (data.startswith(b"ply\n") or data.startswith(b"ply\r")):
        raise MeshFormatError("not a PLY file: PLY files start with the magic line 'ply'")
    end = data.find(b"end_header")
    if end < 0:
        raise MeshFormatError("PLY header is truncated: no 'end_header' line")
    header = data[:end].replace(b"\r\n", b"\n")
    counts = {
        m.group(1).decode("ascii", "replace"): int(m.group(2))
        for m in _PLY_ELEMENT.finditer(header)
    }
    fmt = re.search(rb"^format\s+(\S+)", header, re.MULTILINE)
    return counts, fmt.group(1) if fmt else b""


def _ply_polygons(raw: object) -> tuple[np.ndarray, np.ndarray]:
    """Corner counts and flat indices from trimesh's raw ``vertex_indices``."""
    if isinstance(raw, np.ndarray) and raw.dtype.names and "f1" in raw.dtype.names:
        idx = np.asarray(raw["f1"])
        if idx.dtype != object:
            idx = idx.reshape(len(raw), -1)
            return np.full(idx.shape[0], idx.shape[1], np.int64), idx.ravel().astype(np.int64)
        raw = idx
    arr = np.asarray(raw)
    if arr.dtype != object and arr.ndim == 2:
        return np.full(arr.shape[0], arr.shape[1], np.int64), arr.ravel().astype(np.int64)
    items = [np.asarray(a, dtype=np.int64).ravel() for a in arr.ravel()]
    lengths = np.array([a.size for a in items], np.int64)
    flat = np.concatenate(items) if items else np.zeros(0, np.int64)
    return lengths, flat


def _load_ply(data: bytes, max_faces: int) -> Mesh:
    _import_trimesh()
    from trimesh.exchange import ply

    counts, encoding = _ply_header(data)
    n_faces_declared = counts.get("face", 0)
    n_vertices_declared = counts.get("vertex", 0)
    _check_face_budget(n_faces_declared, max_faces)
    if n_vertices_declared == 0:
        raise InvalidMeshError("PLY file has no vertices")
    if n_faces_declared == 0:
        raise InvalidMeshError(
            f"PLY file is a point cloud ({n_vertices_declared} vertices, no faces); "
            "expected a triangle mesh"
        )
    try:
        # fix_texture=False: with per-face (per-corner) ``texcoord`` trimesh would
        # otherwise split vertices along UV seams, changing the vertex list
        loaded = ply.load_ply(
            io.BytesIO(data), fix_texture=False, prefer_color=None, skip_materials=True
        )
    except (ValueError, IndexError, TypeError, KeyError, struct.error) as exc:
        msg = _one_line(exc)
        if "length" in msg.lower() or "size" in msg.lower() or "buffer" in msg.lower():
            raise MeshFormatError(
                f"PLY file is truncated or malformed ({encoding.decode('ascii', 'replace')}): {msg}"
            ) from None
        raise
    raw = loaded.get("metadata", {}).get("_ply_raw", {})
    vertices = np.asarray(loaded.get("vertices", np.zeros((0, 3))))
    if vertices.shape[0] != n_vertices_declared:
        raise MeshFormatError(
            f"PLY file is truncated: header declares {n_vertices_declared} vertices, "
            f"{vertices.shape[0]} were read"
        )
    face_el = raw.get("face", {}) if isinstance(raw, dict) else {}
    face_data = face_el.get("data") if isinstance(face_el, dict) else None
    if face_data is None:
        raise MeshFormatError("PLY face element could not be read")
    if isinstance(face_data, dict):
        key = next((k for k in face_data if "vertex_ind" in k), None)
        polys = face_data[key] if key else None
    elif face_data.dtype.names:
        key = next((k for k in face_data.dtype.names if "vertex_ind" in k), None)
        polys = face_data[key] if key else None
    else:
        polys = None
    if polys is None:
        raise MeshFormatError("PLY face element has no 'vertex_indices' list property")
    lengths, flat = _ply_polygons(polys)
    if lengths.size != n_faces_declared or (lengths.size and lengths.min() == 0):
        read = int((lengths > 0).sum())
        raise MeshFormatError(
            f"PLY file is truncated: header declares {n_faces_declared} faces, {read} were read"
        )
    faces = _fan_triangulate(lengths, flat)
    order = (
        _AS_IN_FILE if lengths.max() == 3 else _AS_IN_FILE + "; polygons fan-triangulated in place"
    )
    return _finalize(vertices, faces, "ply", order, max_faces)
