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

from toothseg.geometry.topology import (
    EdgeTopology,
    _accumulate,
    _cross_rows,
    edge_topology,
)
from toothseg.types import check_mesh_arrays

__all__ = [
    "cotangent_laplacian",
    "mean_curvature",
    "boundary_vertex_mask",
    "sorted_unique",
    "edge_cotan_weights",
    "laplacian_from_edge_weights",
    "crease_curvature",
]


def sorted_unique(a: np.ndarray) -> np.ndarray:
    """Sorted unique values of a 1-D array (sort + mask).

    ``np.unique`` without ``return_*`` arguments takes a hash-based path in
    numpy 2.x that is about 30x slower than sorting for the int64 edge keys
    used here (330 ms vs 10 ms for 700k keys).
    """
    s = np.sort(np.asarray(a).ravel())
    if len(s) < 2:
        return s
    keep = np.empty(len(s), dtype=bool)
    keep[0] = True
    np.not_equal(s[1:], s[:-1], out=keep[1:])
    return s[keep]


_check = check_mesh_arrays  # kept under this name for parameterize / trim


def _cotangents_and_normals(
    v: np.ndarray, f: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-face corner cotangents, squared edge lengths, areas and normals.

    Returns
    -------
    cot : (m, 3) float64
        cot of the angle at corner k (opposite edge (k+1, k+2)).
    l2 : (m, 3) float64
        squared length of the edge opposite corner k.
    area : (m,) float64
    normal : (3, m) float64
        Face normal as wound, length 2 * area (component-major).
    """
    vt = np.ascontiguousarray(v.T)
    p0, p1, p2 = vt[:, f[:, 0]], vt[:, f[:, 1]], vt[:, f[:, 2]]
    e0 = p2 - p1  # opposite corner 0
    e1 = p0 - p2  # opposite corner 1
    e2 = p1 - p0  # opposite corner 2

    def dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        result: np.ndarray = a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
        return result

    l2 = np.stack([dot(e0, e0), dot(e1, e1), dot(e2, e2)], axis=1)
    nrm = _cross_rows(e2, -e1)  # (p1-p0) x (p2-p0)
    dbl = np.sqrt(dot(nrm, nrm))  # 2 * area
    area = 0.5 * dbl
    # cot at corner k = dot of the two edges leaving k / |cross|
    dots = -np.stack([dot(e2, e1), dot(e0, e2), dot(e1, e0)], axis=1)
    safe = np.where(dbl > 1e-300, dbl, np.inf)
    cot = dots / safe[:, None]
    return cot, l2, area, nrm


def _cotangents(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(cot, l2, area)`` of :func:`_cotangents_and_normals`."""
    cot, l2, area, _ = _cotangents_and_normals(v, f)
    return cot, l2, area


def _edge_cotan_weights(cot: np.ndarray, topo: EdgeTopology) -> np.ndarray:
    """(k,) float64 ``(cot a + cot b) / 2`` per edge (one term on boundary edges)."""
    # half-edge (c, c+1) is opposite corner c+2
    return 0.5 * np.bincount(
        topo.he_edge, weights=cot[:, [2, 0, 1]].ravel(), minlength=len(topo.edges)
    )


def _laplacian_from_edges(w: np.ndarray, edges: np.ndarray, n: int) -> sp.csr_matrix:
    """PSD graph Laplacian, ``L_ij = -w_ij`` and rows summing to zero, as CSR."""
    i, j = edges[:, 0], edges[:, 1]
    diag = np.bincount(i, weights=w, minlength=n) + np.bincount(j, weights=w, minlength=n)
    ar = np.arange(n)
    rows = np.concatenate([i, j, ar])
    cols = np.concatenate([j, i, ar])
    vals = np.concatenate([-w, -w, diag])
    L = sp.csr_matrix((vals, (rows, cols)), shape=(n, n))
    L.sort_indices()
    return L


def edge_cotan_weights(
    vertices: np.ndarray, faces: np.ndarray, topology: EdgeTopology | None = None
) -> np.ndarray:
    """Cotangent weight ``(cot a + cot b) / 2`` of every edge (one term on boundary edges).

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    topology : EdgeTopology, optional
        :func:`edge_topology` of ``faces``; its ``edges`` give the order of the result.

    Returns
    -------
    w : (k,) float64
        One weight per ``topology.edges`` row; negative across obtuse pairs.
    """
    v, f = _check(vertices, faces)
    topo = edge_topology(f, v.shape[0]) if topology is None else topology
    cot, _, _ = _cotangents(v, f)
    return _edge_cotan_weights(cot, topo)


def laplacian_from_edge_weights(
    weights: np.ndarray, edges: np.ndarray, n_vertices: int
) -> sp.csr_matrix:
    """Graph Laplacian ``L_ij = -w_ij``, rows summing to zero, as sorted CSR.

    Parameters
    ----------
    weights : (k,) float64
    edges : (k, 2) int64
    n_vertices : int

    Returns
    -------
    (n, n) scipy.sparse.csr_matrix
    """
    w = np.asarray(weights, dtype=np.float64)
    e = np.asarray(edges, dtype=np.int64)
    if e.ndim != 2 or e.shape[1] != 2 or len(w) != len(e):
        raise ValueError(f"weights {w.shape} and edges {e.shape} must be (k,) and (k, 2)")
    return _laplacian_from_edges(w, e, int(n_vertices))


def _mixed_areas(
    f: np.ndarray, cot: np.ndarray, l2: np.ndarray, area: np.ndarray, n: int
) -> np.ndarray:
    # Voronoi part at corner k: (l2_{k+1} cot_{k+1} + l2_{k+2} cot_{k+2}) / 8
    lc = l2 * cot
    vor = (lc[:, [1, 2, 0]] + lc[:, [2, 0, 1]]) / 8.0
    obtuse: np.ndarray = np.asarray(cot < 0)  # angle > 90 deg at that corner
    any_obtuse: np.ndarray = obtuse[:, 0] | obtuse[:, 1] | obtuse[:, 2]
    corner_area = np.where(
        any_obtuse[:, None], np.where(obtuse, area[:, None] / 2.0, area[:, None] / 4.0), vor
    )
    return np.bincount(f.ravel(), weights=corner_area.ravel(), minlength=n)


def cotangent_laplacian(
    vertices: np.ndarray, faces: np.ndarray, topology: EdgeTopology | None = None
) -> tuple[sp.csr_matrix, np.ndarray]:
    """Cotangent Laplacian and mixed Voronoi vertex areas.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    topology : EdgeTopology, optional
        :func:`edge_topology` of ``faces``, when the caller has it already.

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
    topo = edge_topology(f, n) if topology is None else topology
    cot, l2, area = _cotangents(v, f)
    L = _laplacian_from_edges(_edge_cotan_weights(cot, topo), topo.edges, n)
    return L, _mixed_areas(f, cot, l2, area, n)


def boundary_vertex_mask(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """(n,) bool: vertex lies on an edge used by exactly one face."""
    f = np.asarray(faces, dtype=np.int64)
    return edge_topology(f, n_vertices).boundary_vertices(n_vertices)


def mean_curvature(
    vertices: np.ndarray, faces: np.ndarray, topology: EdgeTopology | None = None
) -> np.ndarray:
    """Signed mean curvature per vertex in 1/(mesh unit), i.e. 1/mm for scans.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    topology : EdgeTopology, optional
        :func:`edge_topology` of ``faces``, when the caller has it already.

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
    topo = edge_topology(f, n) if topology is None else topology
    cot, l2, area, fn = _cotangents_and_normals(v, f)
    w = _edge_cotan_weights(cot, topo)
    mass = _mixed_areas(f, cot, l2, area, n)
    # (L x)_i = sum_j w_ij (x_i - x_j), per edge
    i, j = topo.edges[:, 0], topo.edges[:, 1]
    lx = np.empty((n, 3))
    for c in range(3):
        d = (v[i, c] - v[j, c]) * w
        lx[:, c] = np.bincount(i, weights=d, minlength=n) - np.bincount(j, weights=d, minlength=n)
    vn = _accumulate(f, fn, n)
    norm = np.sqrt(np.einsum("ij,ij->i", vn, vn))
    normals = vn / np.where(norm > 0, norm, 1.0)[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        H: np.ndarray = 0.5 * np.einsum("ij,ij->i", lx, normals) / mass
    H[~np.isfinite(H) | (mass <= 0)] = 0.0
    bnd = topo.boundary_vertices(n)
    if bnd.any():
        # mean of the interior neighbours, over the edges with one boundary end
        bi, bj = bnd[i], bnd[j]
        inner = ~bnd
        cnt = np.bincount(i, weights=inner[j], minlength=n) + np.bincount(
            j, weights=inner[i], minlength=n
        )
        sm = np.bincount(i, weights=np.where(bj, 0.0, H[j]), minlength=n) + np.bincount(
            j, weights=np.where(bi, 0.0, H[i]), minlength=n
        )
        with np.errstate(divide="ignore", invalid="ignore"):
            hb = np.where(cnt > 0, sm / np.where(cnt > 0, cnt, 1.0), 0.0)
        H[bnd] = hb[bnd]
    return H


def crease_curvature(
    vertices: np.ndarray,
    faces: np.ndarray,
    curvature: np.ndarray,
    scale_mm: float = 0.5,
    edges: np.ndarray | None = None,
) -> np.ndarray:
    """Mean curvature as the cut should see it: concavity at a physical scale, not per vertex.

    On fine meshes (median edge below ``scale_mm``) the per-vertex estimate is noisy
    across the one-ring and the cut wobbles by a ring along a crease.  There each
    vertex takes the more concave of its own value and its one-ring mean, which
    widens the crease valley to about ``scale_mm``.  Coarser meshes are returned
    unchanged (measured: at 16k faces / 0.9 mm edges this would cost 0.05 points of
    oracle accuracy; at 200k faces / 0.25 mm it lowers DCD from 0.040 to 0.028 mm).

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    curvature : (n,) float64
        Signed mean curvature, negative in concavities.
    scale_mm : float
    edges : (e, 2) int64, optional
        The mesh's unique edges, when the caller has them.

    Returns
    -------
    (n,) float64
    """
    v, f = check_mesh_arrays(vertices, faces)
    h = np.asarray(curvature, np.float64)
    if h.shape != (len(v),):
        raise ValueError(f"curvature must have shape ({len(v)},), got {h.shape}")
    if edges is None:
        edges = edge_topology(f, len(v)).edges
    length = np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1)
    if length.size == 0 or float(np.median(length)) >= scale_mm:
        return h.copy()
    a, b = edges[:, 0], edges[:, 1]
    total = np.bincount(a, weights=h[b], minlength=len(v)) + np.bincount(
        b, weights=h[a], minlength=len(v)
    )
    count = np.bincount(a, minlength=len(v)) + np.bincount(b, minlength=len(v))
    ring = np.divide(total, count, out=h.copy(), where=count > 0)
    result: np.ndarray = np.minimum(h, ring)
    return result
