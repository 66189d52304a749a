"""Wavefront OBJ, read here in file order (trimesh splits objects and drops unreferenced
vertices).
"""

from __future__ import annotations

import re

import numpy as np

from toothseg.errors import (
    InvalidMeshError,
    MeshFormatError,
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


def _load_obj(data: bytes, max_faces: int) -> Mesh:
    text = _decode_text(data, "obj")
    lines = text.splitlines()
    kinds = np.array([ln[:2] for ln in lines])
    is_v = (kinds == "v ") | (kinds == "v\t")
    is_f = (kinds == "f ") | (kinds == "f\t")
    n_f_lines = int(is_f.sum())
    _check_face_budget(n_f_lines, max_faces)
    if not is_v.any():
        raise MeshFormatError("OBJ file has no 'v' vertex lines")
    v_lines = [lines[i][2:] for i in np.flatnonzero(is_v)]
    vertices = _floats(v_lines, 3, "OBJ vertex")
    if n_f_lines == 0:
        return _finalize(vertices, np.zeros((0, 3), np.int64), "obj", _AS_IN_FILE, max_faces)
    f_idx = np.flatnonzero(is_f)
    # vertex count seen before each face line, for negative (relative) indices
    n_before = np.cumsum(is_v)[f_idx]
    f_text = [lines[i][2:].split("#", 1)[0] for i in f_idx]
    joined = re.sub(r"/\S*", "", "\n".join(f_text))
    rows = joined.split("\n")
    tokens = joined.split()
    if len(tokens) == 3 * len(rows):
        lengths = np.full(len(rows), 3, np.int64)
    else:
        lengths = np.array([len(r.split()) for r in rows], np.int64)
    try:
        idx = np.array(tokens, dtype=np.int64)
    except ValueError:
        raise MeshFormatError("OBJ face line has a non-integer vertex index") from None
    if (idx == 0).any():
        raise InvalidMeshError("OBJ face index 0 is invalid (OBJ indices start at 1)")
    rel = np.repeat(n_before, lengths)
    idx = np.where(idx > 0, idx - 1, rel + idx)
    faces = _fan_triangulate(lengths, idx)
    order = (
        _AS_IN_FILE if lengths.max() == 3 else _AS_IN_FILE + "; polygons fan-triangulated in place"
    )
    return _finalize(vertices, faces, "obj", order, max_faces)
