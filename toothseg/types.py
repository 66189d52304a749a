"""Plain data containers shared by the pipeline stages."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from toothseg.errors import InvalidMeshError


@dataclass
class Mesh:
    """A triangle mesh exactly as loaded, in the input's own order.

    Attributes
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
        Indices into ``vertices``.  Degenerate faces are kept.
    source_format : str
        ``"stl"``, ``"ply"``, ``"obj"``, ``"off"``, ``"glb"`` or ``"array"``.
    vertex_order : str
        Human-readable statement of what the vertex order is (e.g. for STL:
        first occurrence of each merged position).
    """

    vertices: np.ndarray
    faces: np.ndarray
    source_format: str = "array"
    vertex_order: str = "as given"

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])


@dataclass
class RepairStep:
    """One repair that was applied, for the ``repairs`` report."""

    action: str
    count: int
    detail: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {"action": self.action, "count": int(self.count), "detail": self.detail}


@dataclass
class WorkMesh:
    """The repaired, disk-like sub-mesh the parameterization runs on.

    Attributes
    ----------
    vertices : (k, 3) float64
    faces : (l, 3) int64
    vertex_map : (k,) int64
        Index of each working vertex in the original :class:`Mesh`.
        Vertices added by hole filling (if any) are ``-1``.
    face_map : (l,) int64
        Index of each working face in the original mesh, ``-1`` for faces added
        by hole filling.
    trimmed_vertices : (t,) int64
        Original vertex indices removed as palate / tongue flap / gum far from
        the teeth; they are labelled gum (0).
    repairs : list of RepairStep
    """

    vertices: np.ndarray
    faces: np.ndarray
    vertex_map: np.ndarray
    face_map: np.ndarray
    trimmed_vertices: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    repairs: list[RepairStep] = field(default_factory=list)


def check_mesh_arrays(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Validate a triangle mesh given as arrays; the one check every stage uses.

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (m, 3) int
        ``m > 0``, every index in ``[0, n)``.

    Returns
    -------
    vertices : (n, 3) float64
    faces : (m, 3) int64

    Raises
    ------
    InvalidMeshError
        Wrong shapes or dtype, out-of-range indices, NaN or infinite coordinates.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise InvalidMeshError(f"vertices must have shape (n, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0:
        raise InvalidMeshError(f"faces must have shape (m, 3) with m > 0, got {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        raise InvalidMeshError(f"faces must be integer indices, got dtype {f.dtype}")
    f = f.astype(np.int64, copy=False)
    n = v.shape[0]
    if f.min() < 0 or f.max() >= n:
        raise InvalidMeshError(f"face indices must lie in [0, {n - 1}], got [{f.min()}, {f.max()}]")
    if not np.isfinite(v).all():
        raise InvalidMeshError("vertices contain NaN or infinite coordinates")
    return v, f
