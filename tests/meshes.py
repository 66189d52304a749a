"""Small mesh builders shared by the tests."""

from __future__ import annotations

import numpy as np


def grid_faces(nx: int, ny: int) -> np.ndarray:
    """Triangles of a regular grid of ``(nx + 1) x (ny + 1)`` vertices, indexed ``i * (ny + 1) + j``.

    Each cell ``(a, b, c, d)`` = ``(i,j), (i+1,j), (i+1,j+1), (i,j+1)`` gives the faces
    ``(a, b, c)`` (all cells first) then ``(a, c, d)``, counter-clockwise in the xy-plane.

    Returns
    -------
    (2 * nx * ny, 3) int64
    """
    idx = np.arange((nx + 1) * (ny + 1)).reshape(nx + 1, ny + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
