"""OFF, read here in file order (trimesh moves triangles ahead of quads)."""

from __future__ import annotations

import re

import numpy as np

from toothseg.errors import (
    InvalidMeshError,
    MeshFormatError,
    ToothSegError,
)
from toothseg.io._common import (
    _AS_IN_FILE,
    _check_face_budget,
    _decode_text,
    _fan_triangulate,
    _finalize,
    _floats,
)
from toothseg.types import Mesh


def _load_off(data: bytes, max_faces: int) -> Mesh:
    text = _decode_text(data, "off")
    lines = [ln.split("#", 1)[0].strip() for ln in text.splitlines()]
    lines = [ln for ln in lines if ln]
    if not lines or not re.match(r"^(ST)?C?N?4?OFF\b", lines[0]):
        raise MeshFormatError("not an OFF file: OFF files start with the keyword 'OFF'")
    rest = lines[0].split()[1:]  # counts may share the keyword line
    body = lines[1:]
    if not rest:
        if not body:
            raise MeshFormatError("OFF file is truncated: no vertex/face count line")
        rest = body[0].split()
        body = body[1:]
    try:
        n_v, n_f = int(rest[0]), int(rest[1])
    except (ValueError, IndexError):
        raise MeshFormatError("OFF count line must be 'n_vertices n_faces n_edges'") from None
    _check_face_budget(n_f, max_faces)
    if n_v <= 0:
        raise InvalidMeshError("OFF file has no vertices")
    if n_f <= 0:
        raise InvalidMeshError(
            f"OFF file is a point cloud ({n_v} vertices, no faces); expected a triangle mesh"
        )
    if len(body) < n_v + n_f:
        raise MeshFormatError(
            f"OFF file is truncated: header declares {n_v} vertices and {n_f} faces, "
            f"the file has {len(body)} data lines"
        )
    vertices = _floats(body[:n_v], 3, "OFF vertex")
    f_lines = body[n_v : n_v + n_f]
    tokens = " ".join(f_lines).split()
    try:
        if len(tokens) == 4 * n_f:
            arr = np.array(tokens, dtype=np.int64).reshape(n_f, 4)
            lengths, flat = arr[:, 0], arr[:, 1:].ravel()
            if (lengths != 3).any():
                raise MeshFormatError("OFF face line's corner count does not match its indices")
        else:
            rows = [ln.split() for ln in f_lines]
            lengths = np.array([int(r[0]) for r in rows], np.int64)
            if (lengths < 0).any() or any(
                len(r) < 1 + k for r, k in zip(rows, lengths, strict=True)
            ):
                raise MeshFormatError("OFF face line has fewer indices than its corner count")
            flat = np.array(
                [t for r, k in zip(rows, lengths, strict=True) for t in r[1 : 1 + k]], np.int64
            )
    except ValueError as exc:
        if isinstance(exc, ToothSegError):
            raise
        raise MeshFormatError("OFF face line has a non-integer vertex index") from None
    faces = _fan_triangulate(lengths, flat)
    order = (
        _AS_IN_FILE if lengths.max() == 3 else _AS_IN_FILE + "; polygons fan-triangulated in place"
    )
    return _finalize(vertices, faces, "off", order, max_faces)
