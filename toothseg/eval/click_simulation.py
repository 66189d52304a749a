"""Simulated users for the interactive partition: clicks taken from ground truth.

The user clicks the two interproximal gaps of a tooth.  From labels, the gap
between a tooth and its neighbour along the arch is the middle of the line where
their labels meet (the vertex of that contact nearest to its mean).  A tooth with
no neighbour on one side (a last molar, a gap) gets the point of its own boundary
furthest along the arch away from the other click.
"""

from __future__ import annotations

import numpy as np

from toothseg.types import check_mesh_arrays

__all__ = ["arch_neighbours", "interproximal_point", "simulated_clicks"]


def arch_neighbours(fdi: int) -> tuple[int, int]:
    """The FDI numbers beside a tooth along the arch: (mesial, distal).

    The mesial neighbour of a central incisor is the other central incisor.
    """
    quad, pos = divmod(int(fdi), 10)
    if pos == 1:
        mesial = {1: 21, 2: 11, 3: 41, 4: 31}[quad]
    else:
        mesial = fdi - 1
    return mesial, fdi + 1


def _edges(faces: np.ndarray) -> np.ndarray:
    return np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])


def interproximal_point(
    vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray, a: int, b: int
) -> np.ndarray | None:
    """(3,) the gap between teeth ``a`` and ``b``: of the vertices on edges joining the two
    labels, the one nearest to their mean; None when they do not touch.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    labels : (n,) int
    a, b : int
    """
    v, f = check_mesh_arrays(vertices, faces)
    lab = np.asarray(labels)
    e = _edges(f)
    la, lb = lab[e[:, 0]], lab[e[:, 1]]
    m = ((la == a) & (lb == b)) | ((lb == a) & (la == b))
    if m.sum() < 2:
        return None
    ids = np.unique(e[m].ravel())
    c = v[ids].mean(axis=0)
    return np.asarray(v[ids[np.argmin(np.linalg.norm(v[ids] - c, axis=1))]])


def simulated_clicks(
    vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray, fdi: int
) -> np.ndarray | None:
    """Two clicks at the interproximal gaps of tooth ``fdi``.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    labels : (n,) int
        FDI label per vertex (0 = gum).
    fdi : int

    Returns
    -------
    (2, 3) float64 or None
        ``None`` when the tooth is absent or touches neither neighbour.
    """
    v, f = check_mesh_arrays(vertices, faces)
    lab = np.asarray(labels)
    if lab.shape != (len(v),):
        raise ValueError(f"labels must have shape ({len(v)},), got {lab.shape}")
    tooth = lab == fdi
    if not tooth.any():
        return None
    e = _edges(f)
    la, lb = lab[e[:, 0]], lab[e[:, 1]]
    pts = [interproximal_point(v, f, lab, fdi, nb) for nb in arch_neighbours(fdi)]
    if pts[0] is None and pts[1] is None:
        return None
    cross = (la == fdi) != (lb == fdi)
    rim = np.unique(e[cross].ravel())
    rim = rim[lab[rim] == fdi]
    centre = v[tooth].mean(axis=0)
    for k in range(2):
        if pts[k] is None:
            other = pts[1 - k]
            assert other is not None
            d = centre - other
            d = d / max(float(np.linalg.norm(d)), 1e-12)
            pts[k] = v[rim[np.argmax((v[rim] - centre) @ d)]]
    return np.array(pts, dtype=np.float64)
