"""STL (binary and ASCII) through trimesh's low-level reader; equal corners merged, numbered
by first occurrence.
"""

from __future__ import annotations

import io
import struct

import numpy as np

from toothseg.errors import (
    InvalidMeshError,
    MeshFormatError,
)
from toothseg.io._common import (
    _STL_ORDER,
    _check_face_budget,
    _finalize,
    _import_trimesh,
)
from toothseg.types import Mesh


def _binary_stl_size_ok(data: bytes) -> bool:
    if len(data) < 84:
        return False
    count: int = struct.unpack_from("<I", data, 80)[0]
    return len(data) == 84 + 50 * count


def _looks_ascii_stl(data: bytes) -> bool:
    head = data[:1024]
    return (
        head.lstrip().lower().startswith(b"solid")
        and b"facet" in head.lower()
        and b"\x00" not in head
    )


def row_hash(rows: np.ndarray) -> np.ndarray:
    """64-bit hash of the bits of each row of three float64 values.

    Parameters
    ----------
    rows : (k, 3) float64, C-contiguous
        Normalise ``-0.0`` first (``rows + 0.0``) if it should equal ``0.0``.

    Returns
    -------
    (k,) uint64
        Equal rows have equal hashes.  Each word is folded (``w ^ (w >> 32)``)
        before the multiply, so coordinates converted from float32 (low 29
        mantissa bits zero) still spread over all 64 bits.
    """
    bits = rows.view(np.uint64)
    h = np.zeros(rows.shape[0], np.uint64)
    for j, mult in enumerate((0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9)):
        w = bits[:, j] ^ (bits[:, j] >> np.uint64(32))
        w *= np.uint64(mult)
        h ^= w ^ (w >> np.uint64(29))
        h *= np.uint64(0xBF58476D1CE4E5B9)
    return h


_STL_RECORD = np.dtype([("normal", "<f4", (3,)), ("corners", "<f4", (3, 3)), ("attr", "<u2")])


def _merge_stl_corners(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge exactly-equal corner positions, numbering by first occurrence.

    One sort of a 64-bit hash of each corner's coordinate bits (no stable
    sort needed: the first occurrence of each group is its smallest index),
    checked exactly against the coordinates; a hash collision falls back to an
    exact ``np.unique`` over the rows' bytes.

    Parameters
    ----------
    corners : (3m, 3) float
        Triangle corners in file order.

    Returns
    -------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    """
    c = np.ascontiguousarray(corners, dtype=np.float64) + 0.0  # -0.0 -> 0.0
    k = c.shape[0]
    h = row_hash(c)
    perm = np.argsort(h)
    hs = h[perm]
    new = np.empty(k, bool)
    new[:1] = True
    np.not_equal(hs[1:], hs[:-1], out=new[1:])
    starts = np.flatnonzero(new)
    first = np.minimum.reduceat(perm, starts) if k else np.zeros(0, np.int64)
    inverse = np.empty(k, np.int64)
    inverse[perm] = np.cumsum(new) - 1
    if not np.array_equal(c[first[inverse]], c):  # hash collision: exact fallback
        rows = c.view(np.dtype((np.void, c.dtype.itemsize * 3))).ravel()
        _, first, inverse = np.unique(rows, return_index=True, return_inverse=True)
        inverse = inverse.ravel()
    # renumber groups by first occurrence in the corner stream
    is_first = np.zeros(k, bool)
    is_first[first] = True
    rank = np.cumsum(is_first) - 1
    vertices = c[is_first]
    faces = rank[first[inverse]].reshape(-1, 3)
    return vertices, faces


def _load_stl(data: bytes, max_faces: int) -> Mesh:
    if _looks_ascii_stl(data) and not _binary_stl_size_ok(data):
        _import_trimesh()
        from trimesh.exchange import stl

        n_est = data.lower().count(b"endfacet")
        _check_face_budget(n_est, max_faces)
        if n_est == 0:
            raise InvalidMeshError("ASCII STL file has no facets")
        loaded = stl.load_stl_ascii(io.BytesIO(data))
        # trimesh may read several solids; concatenate in file order
        if isinstance(loaded, list):
            corners = np.concatenate([np.asarray(d["vertices"]) for d in loaded])
        else:
            corners = np.asarray(loaded["vertices"])
        if corners.shape[0] != 3 * n_est:
            raise MeshFormatError(
                f"ASCII STL is truncated or malformed: {n_est} facets but "
                f"{corners.shape[0]} corners"
            )
    else:
        if len(data) < 84:
            raise MeshFormatError(
                f"binary STL is truncated: {len(data)} bytes, the header alone needs 84"
            )
        (count,) = struct.unpack_from("<I", data, 80)
        _check_face_budget(int(count), max_faces)
        expected = 84 + 50 * int(count)
        if len(data) < expected:
            raise MeshFormatError(
                f"binary STL is truncated: header declares {count} triangles "
                f"({expected} bytes) but the file has {len(data)} bytes"
            )
        if count == 0:
            raise InvalidMeshError("binary STL declares 0 triangles")
        records = np.frombuffer(data, dtype=_STL_RECORD, count=int(count), offset=84)
        corners = records["corners"].reshape(-1, 3)
    if not np.isfinite(corners).all():
        bad = int(np.flatnonzero(~np.isfinite(corners).all(axis=1))[0]) // 3
        raise InvalidMeshError(f"STL has NaN or infinite coordinates (first: triangle {bad})")
    vertices, faces = _merge_stl_corners(corners)
    return _finalize(vertices, faces, "stl", _STL_ORDER, max_faces)
