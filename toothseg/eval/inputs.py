"""Input checks shared by the evaluation measures: mesh arrays, label arrays, and labels
given per vertex or per face turned into per-face labels.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from toothseg.errors import ToothSegError
from toothseg.geometry.labels import face_labels_from_vertex_labels
from toothseg.types import check_mesh_arrays

_check_mesh = check_mesh_arrays


def _check_labels(labels: Any, length: int, name: str) -> np.ndarray:
    arr = np.asarray(labels)
    if arr.ndim != 1 or arr.shape[0] != length:
        raise ToothSegError(f"{name} must have shape ({length},), got {arr.shape}")
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        if not np.all(np.mod(arr, 1) == 0):
            raise ToothSegError(f"{name} must be integer labels, got dtype {arr.dtype}")
    return arr.astype(np.int64, copy=False)


def _as_face_labels(
    faces: np.ndarray, n_vertices: int, labels: Any, name: str, on: str
) -> np.ndarray:
    """Return per-face labels from per-face or per-vertex ``labels``."""
    arr = np.asarray(labels)
    m = faces.shape[0]
    if on == "auto":
        if arr.ndim == 1 and arr.shape[0] == m and m != n_vertices:
            on = "faces"
        elif arr.ndim == 1 and arr.shape[0] == n_vertices and m != n_vertices:
            on = "vertices"
        elif arr.ndim == 1 and arr.shape[0] == m == n_vertices:
            raise ToothSegError(
                f"{name} has length {m}, which is both the vertex and the face count; "
                "pass on='vertices' or on='faces'"
            )
        else:
            raise ToothSegError(
                f"{name} must have one label per vertex ({n_vertices}) or per face ({m}), "
                f"got shape {arr.shape}"
            )
    if on == "faces":
        return _check_labels(arr, m, name)
    if on == "vertices":
        return face_labels_from_vertex_labels(faces, _check_labels(arr, n_vertices, name))
    raise ToothSegError(f"on must be 'auto', 'vertices' or 'faces', got {on!r}")
