"""Helpers shared by the mesh readers: trimesh import, messages, face budget, fan
triangulation, the final checks of every loader, the text-format number readers.
"""

from __future__ import annotations

import threading

import numpy as np

from toothseg.errors import (
    InvalidMeshError,
    MeshFormatError,
    MeshTooLargeError,
    UnsupportedFormatError,
)
from toothseg.types import Mesh

_TRIMESH_LOCK = threading.Lock()


def _import_trimesh() -> None:
    """Import trimesh's loaders once, under a lock.

    trimesh imports its exchange modules lazily; two threads loading files at the
    same time can see a half-initialised module (``cannot import name
    '_ply_exporters' from partially initialized module``).  Every loader calls this
    first, so the first import happens in one thread only.
    """
    with _TRIMESH_LOCK:
        import trimesh  # noqa: F401
        import trimesh.exchange.gltf  # noqa: F401
        import trimesh.exchange.ply  # noqa: F401
        import trimesh.exchange.stl  # noqa: F401


SUPPORTED_FORMATS: tuple[str, ...] = ("stl", "ply", "obj", "off", "glb", "vtp")

_AS_IN_FILE = "as in the file"
_STL_ORDER = (
    "STL has no vertex list: exactly-equal corner positions were merged and vertices "
    "are numbered in order of first occurrence in the file's triangle corners"
)
_MAX_MSG = 300


def _one_line(text: object) -> str:
    """First line of ``text``, shortened, for exception messages."""
    s = str(text).strip().splitlines()
    line = s[0] if s else ""
    return line if len(line) <= _MAX_MSG else line[: _MAX_MSG - 3] + "..."


def _normalise_type(file_type: str) -> str:
    ft = file_type.strip().lower().lstrip(".")
    if ft not in SUPPORTED_FORMATS:
        raise UnsupportedFormatError(
            f"unsupported mesh format {file_type!r}; supported: {', '.join(SUPPORTED_FORMATS)}"
        )
    return ft


# --------------------------------------------------------------------------- helpers


def _check_face_budget(n_faces: int, max_faces: int) -> None:
    if n_faces > max_faces:
        raise MeshTooLargeError(
            f"mesh has {n_faces} faces, more than the limit of max_faces={max_faces}"
        )


def _fan_triangulate(lengths: np.ndarray, flat: np.ndarray) -> np.ndarray:
    """Fan-triangulate polygons in place.

    Parameters
    ----------
    lengths : (p,) int64
        Corner count of each polygon (all >= 3).
    flat : (sum(lengths),) int64
        Concatenated corner indices.

    Returns
    -------
    (sum(lengths - 2), 3) int64
        Triangles ``[c0, ci, ci+1]`` of each polygon, in polygon order.
    """
    lengths = np.asarray(lengths, np.int64)
    if lengths.size and lengths.min() < 3:
        bad = int(np.flatnonzero(lengths < 3)[0])
        raise InvalidMeshError(f"face {bad} has {int(lengths[bad])} corners; faces need at least 3")
    if lengths.size and int(lengths.max()) == 3 and int(lengths.min()) == 3:
        return flat.reshape(-1, 3).astype(np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    n_tri = lengths - 2
    poly = np.repeat(np.arange(lengths.size), n_tri)
    # position of each triangle inside its polygon: 0 .. n_tri - 1
    local = np.arange(int(n_tri.sum())) - np.repeat(np.cumsum(n_tri) - n_tri, n_tri)
    s = starts[poly]
    return np.stack([flat[s], flat[s + local + 1], flat[s + local + 2]], axis=1).astype(np.int64)


def _finalize(
    vertices: np.ndarray, faces: np.ndarray, fmt: str, order: str, max_faces: int
) -> Mesh:
    """Validate the parsed arrays and build the :class:`Mesh`."""
    vertices = np.asarray(vertices)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or vertices.shape[0] == 0:
        raise InvalidMeshError(f"{fmt.upper()} file has no vertices")
    if faces.size == 0:
        raise InvalidMeshError(
            f"{fmt.upper()} file is a point cloud ({vertices.shape[0]} vertices, no faces); "
            "expected a triangle mesh"
        )
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise InvalidMeshError(f"faces must be triangles, got an array of shape {faces.shape}")
    _check_face_budget(int(faces.shape[0]), max_faces)
    vertices = vertices.astype(np.float64, copy=False)
    finite = np.isfinite(vertices).all(axis=1)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        raise InvalidMeshError(
            f"{bad.size} vertices have NaN or infinite coordinates (first: vertex {int(bad[0])})"
        )
    if not np.issubdtype(faces.dtype, np.integer):
        if not np.isfinite(faces).all() or (faces != np.round(faces)).any():
            raise InvalidMeshError("face indices are not integers")
    faces = faces.astype(np.int64, copy=False)
    lo, hi = int(faces.min()), int(faces.max())
    n = int(vertices.shape[0])
    if lo < 0:
        raise InvalidMeshError(
            f"negative face index {lo} (face {int(np.argmin(faces.min(axis=1)))})"
        )
    if hi >= n:
        raise InvalidMeshError(
            f"face index {hi} is out of range for {n} vertices "
            f"(face {int(np.argmax(faces.max(axis=1)))})"
        )
    return Mesh(
        vertices=np.ascontiguousarray(vertices),
        faces=np.ascontiguousarray(faces),
        source_format=fmt,
        vertex_order=order,
    )


# --------------------------------------------------------------------------- text formats


def _decode_text(data: bytes, fmt: str) -> str:
    if b"\x00" in data[: 1 << 16]:
        raise MeshFormatError(f"{fmt.upper()} files are text, but this content is binary")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return data.decode("latin-1")


def _floats(lines: list[str], width: int, what: str) -> np.ndarray:
    """Parse ``lines`` of whitespace-separated numbers, keeping ``width`` columns."""
    tokens = " ".join(lines).split()
    if len(tokens) % len(lines) == 0 and len(tokens) // len(lines) >= width:
        arr = np.array(tokens, dtype=np.float64).reshape(len(lines), -1)
    else:  # ragged rows (optional colours / weights on some lines)
        rows = [ln.split() for ln in lines]
        if min(len(r) for r in rows) < width:
            raise MeshFormatError(f"{what}: a line has fewer than {width} numbers")
        arr = np.array([r[:width] for r in rows], dtype=np.float64)
    return arr[:, :width]
