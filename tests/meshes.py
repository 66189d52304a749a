"""Small mesh builders shared by the tests."""

from __future__ import annotations

import numpy as np

from toothseg.eval.click_simulation import interproximal_point
from toothseg.eval.synthetic import SyntheticJaw


def grid_faces(nx: int, ny: int) -> np.ndarray:
    """Triangles of a regular grid of ``(nx + 1) x (ny + 1)`` vertices, indexed
    ``i * (ny + 1) + j``.

    Each cell ``(a, b, c, d)`` = ``(i,j), (i+1,j), (i+1,j+1), (i,j+1)`` gives the faces
    ``(a, b, c)`` (all cells first) then ``(a, c, d)``, counter-clockwise in the xy-plane.

    Returns
    -------
    (2 * nx * ny, 3) int64
    """
    idx = np.arange((nx + 1) * (ny + 1)).reshape(nx + 1, ny + 1)
    a, b, c, d = (
        idx[:-1, :-1].ravel(),
        idx[1:, :-1].ravel(),
        idx[1:, 1:].ravel(),
        idx[:-1, 1:].ravel(),
    )
    return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def gap_point(jaw: SyntheticJaw, a: int, b: int) -> list[float]:
    """The interproximal click between teeth ``a`` and ``b`` (from the exact labels)."""
    p = interproximal_point(jaw.mesh.vertices, jaw.mesh.faces, jaw.labels, a, b)
    assert p is not None, f"teeth {a} and {b} do not touch"
    return [float(x) for x in p]
