"""Discrete cotangent Laplacian and signed mean curvature.

Conventions
-----------
``L`` is the *positive semi-definite* cotangent stiffness matrix

    L_ij = -1/2 (cot a_ij + cot b_ij)   (i != j, edge ij)
    L_ii = -sum_j L_ij

so that ``-(L x)_i / mass_i`` is the Laplace-Beltrami operator of the
position, which equals ``-2 H n`` for the outward unit normal ``n``.  Hence

    H_i = 1/2 * < (L x)_i / mass_i , n_i >

is positive on convex parts (a sphere of radius r with outward normals gives
+1/r), negative in concave parts (the gaps between teeth).  Normals are the
area-weighted vertex normals of the faces as wound (right-hand rule), so the
face winding decides what "outward" means; intraoral scans are wound with
normals pointing out of the tissue.

The mass is the mixed Voronoi area of Meyer et al. (2003): Voronoi area for
non-obtuse triangles, area/2 at the obtuse corner and area/4 at the others.

Boundary vertices: the cotangent formula is biased there (it sees the
boundary's geodesic curvature), so ``mean_curvature`` sets each boundary
vertex to the mean H of its interior neighbours (0 if it has none).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from toothseg.errors import InvalidMeshError

__all__ = ["cotangent_laplacian", "mean_curvature", "vertex_normals", "boundary_vertex_mask"]


def _check(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise InvalidMeshError(f"vertices must have shape (n, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0:
        raise InvalidMeshError(f"faces must have shape (m, 3) with m > 0, got {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        raise InvalidMeshError(f"faces must be integers, got dtype {f.dtype}")
    f = f.astype(np.int64, copy=False)
    if f.min() < 0 or f.max() >= v.shape[0]:
        raise InvalidMeshError(f"face indices must lie in [0, {v.shape[0]}), got [{f.min()}, {f.max()}]")
    if not np.isfinite(v).all():
        raise InvalidMeshError("vertices contain NaN or infinite coordinates")
    return v, f


def _cotangents(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-face corner cotangents, squared edge lengths and areas.

    Returns
    -------
    cot : (m, 3) float64
        cot of the angle at corner k (opposite edge (k+1, k+2)).
    l2 : (m, 3) float64
        squared length of the edge opposite corner k.
    area : (m,) float64
    """
    p0, p1, p2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    e0 = p2 - p1  # opposite corner 0
    e1 = p0 - p2  # opposite corner 1
    e2 = p1 - p0  # opposite corner 2
    l2 = np.stack([np.einsum("ij,ij->i", e, e) for e in (e0, e1, e2)], axis=1)
    dbl = np.linalg.norm(np.cross(e2, -e1), axis=1)  # 2 * area
    area = 0.5 * dbl
    # cot at corner k = dot of the two edges leaving k / |cross|
    dots = np.stack(
        [
            -np.einsum("ij,ij->i", e2, e1),  # corner 0: (p1-p0).(p2-p0)
            -np.einsum("ij,ij->i", e0, e2),  # corner 1: (p2-p1).(p0-p1)
            -np.einsum("ij,ij->i", e1, e0),  # corner 2: (p0-p2).(p1-p2)
        ],
        axis=1,
    )
    safe = np.where(dbl > 1e-300, dbl, np.inf)
    cot = dots / safe[:, None]
    return cot, l2, area


def cotangent_laplacian(vertices: np.ndarray, faces: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray]:
    """Cotangent Laplacian and mixed Voronoi vertex areas.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64

    Returns
    -------
    L : (n, n) scipy.sparse.csr_matrix, float64
        Symmetric positive semi-definite, ``L_ij = -(cot a + cot b)/2``,
        rows sum to zero.  Degenerate (zero-area) faces contribute nothing.
    mass : (n,) float64
        Mixed Voronoi area (Meyer et al.) per vertex; vertices in no face get 0.

    Raises
    ------
    InvalidMeshError
        On malformed arrays.
    """
    v, f = _check(vertices, faces)
    n = v.shape[0]
    cot, l2, area = _cotangents(v, f)
    i = f[:, [1, 2, 0]].ravel()  # edge opposite corner k is (k+1, k+2)
    j = f[:, [2, 0, 1]].ravel()
    w = 0.5 * cot.ravel()
    rows = np.concatenate([i, j, i, j])
    cols = np.concatenate([j, i, i, j])
    vals = np.concatenate([-w, -w, w, w])
    L = sp.coo_matrix((vals, (rows, cols)), shape=(n, n)).tocsr()

    # mixed Voronoi area
    # Voronoi part at corner k: (l2_{k+1} cot_{k+1} + l2_{k+2} cot_{k+2}) / 8
    vor = np.empty_like(cot)
    for k in range(3):
        a, b = (k + 1) % 3, (k + 2) % 3
        vor[:, k] = (l2[:, a] * cot[:, a] + l2[:, b] * cot[:, b]) / 8.0
    obtuse: np.ndarray = np.asarray(cot < 0)  # angle > 90 deg at that corner
    any_obtuse: np.ndarray = np.asarray(obtuse.any(axis=1))
    corner_area = np.where(
        any_obtuse[:, None], np.where(obtuse, area[:, None] / 2.0, area[:, None] / 4.0), vor
    )
    mass = np.bincount(f.ravel(), weights=corner_area.ravel(), minlength=n)
    return L, mass


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals, (n, 3) float64 (zero for isolated vertices)."""
    v, f = _check(vertices, faces)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # length = 2 area
    vn = np.zeros_like(v)
    for k in range(3):
        np.add.at(vn, f[:, k], fn)
    norm = np.linalg.norm(vn, axis=1)
    return vn / np.where(norm > 0, norm, 1.0)[:, None]


def boundary_vertex_mask(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """(n,) bool: vertex lies on an edge used by exactly one face."""
    f = np.asarray(faces, dtype=np.int64)
    e = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    key = e[:, 0] * np.int64(n_vertices) + e[:, 1]
    uniq, cnt = np.unique(key, return_counts=True)
    be = uniq[cnt == 1]
    mask = np.zeros(n_vertices, dtype=bool)
    mask[be // n_vertices] = True
    mask[be % n_vertices] = True
    return mask


def mean_curvature(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Signed mean curvature per vertex in 1/(mesh unit), i.e. 1/mm for scans.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64

    Returns
    -------
    H : (n,) float64
        ``H = 1/2 <L x / mass, n>``: +1/r on a sphere of radius r with outward
        normals, 1/(2r) on a cylinder, 0 on a plane, negative in concavities.
        Boundary vertices take the mean of their interior neighbours (0 if
        none); vertices with zero mass get 0.
    """
    v, f = _check(vertices, faces)
    n = v.shape[0]
    L, mass = cotangent_laplacian(v, f)
    lx = L @ v
    normals = vertex_normals(v, f)
    with np.errstate(divide="ignore", invalid="ignore"):
        H = 0.5 * np.einsum("ij,ij->i", lx, normals) / mass
    H[~np.isfinite(H) | (mass <= 0)] = 0.0
    bnd = boundary_vertex_mask(f, n)
    if bnd.any():
        # adjacency restricted to boundary rows, interior columns
        e = f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
        A = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
        A = ((A + A.T) > 0).astype(np.float64)
        inner = (~bnd).astype(np.float64)
        cnt = A @ inner
        s = A @ (H * inner)
        with np.errstate(divide="ignore", invalid="ignore"):
            hb = np.where(cnt > 0, s / np.where(cnt > 0, cnt, 1.0), 0.0)
        H[bnd] = hb[bnd]
    return H
