"""The tooth-target harmonic field of paper 001 (Eq. 1–9).

The field solves ``Δφ = 0`` in the least-squares form ``[L; C] φ = [0; b]``
(Eq. 2): ``L`` is the cotangent Laplacian (Eq. 3–4) whose edge weights are
multiplied by ``γ`` (Eq. 5), ``γ = f_S`` when either end vertex is concave
(Eq. 6–7) and ``f_L`` otherwise; ``C`` selects the constrained vertices with
weight ``w`` and ``b`` holds ``w`` times their values (Eq. 8–9).

The Laplacian and its weights are built once per mesh with the same code as the
automatic pipeline (:mod:`toothseg.geometry.curvature`); each click pair then solves a
small system on a local region (:func:`solve_local_field`).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from toothseg.geometry.curvature import edge_cotan_weights, laplacian_from_edge_weights
from toothseg.geometry.topology import EdgeTopology, edge_topology, vertex_normals
from toothseg.types import check_mesh_arrays

__all__ = [
    "concave_vertices",
    "damped_laplacian",
    "solve_local_field",
    "cluster_mesh",
    "DEFAULT_F_S",
    "DEFAULT_F_L",
    "DEFAULT_LAMBDA",
    "DEFAULT_WEIGHT",
]

#: weight factor of edges touching a concave vertex.  Paper 001 §3.1 asks for a
#: small value here ("f_S, which is a small value") and §4.2 then prints f_S = 1,
#: f_L = 0.001; with outward normals only the small value in the creases makes
#: the field steep there (measured in benchmarks/results/partition.md: the printed
#: order misses most teeth), so the two numbers are applied that way round.
DEFAULT_F_S = 0.001
#: ... and of all other edges
DEFAULT_F_L = 1.0
#: concavity threshold of Eq. 6 (mm).  Paper 001 uses 1e-6, i.e. any dent; on scans
#: with 0.8–0.9 mm edges (and on the 0.8 mm clusters the field is solved on for finer
#: scans) scanner noise then damps flat crown faces too.  0.03 mm was measured best
#: among 1e-6, 0.01, 0.03, 0.06 and 0.1 (benchmarks/results/partition.md)
DEFAULT_LAMBDA = 0.03
#: soft-constraint weight ``w`` of Eq. 8–9
DEFAULT_WEIGHT = 1000.0


def concave_vertices(
    vertices: np.ndarray,
    faces: np.ndarray,
    normals: np.ndarray | None = None,
    lam: float = DEFAULT_LAMBDA,
    topology: EdgeTopology | None = None,
) -> np.ndarray:
    """Eq. 6–7: vertex ``i`` is concave when ``(mean of its neighbours - v_i) · n_i > λ``.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    normals : (n, 3) float64, optional
        Unit outward vertex normals; area-weighted face normals by default.
    lam : float
        Threshold λ in mesh units (mm).
    topology : EdgeTopology, optional

    Returns
    -------
    (n,) bool
        Vertices in no edge are never concave.
    """
    v, f = check_mesh_arrays(vertices, faces)
    n = len(v)
    topo = edge_topology(f, n) if topology is None else topology
    nrm = vertex_normals(v, f) if normals is None else np.asarray(normals, dtype=np.float64)
    if nrm.shape != v.shape:
        raise ValueError(f"normals must have shape {v.shape}, got {nrm.shape}")
    i, j = topo.edges[:, 0], topo.edges[:, 1]
    deg = np.bincount(i, minlength=n) + np.bincount(j, minlength=n)
    acc = np.empty((n, 3))
    for c in range(3):
        acc[:, c] = np.bincount(i, weights=v[j, c], minlength=n) + np.bincount(
            j, weights=v[i, c], minlength=n
        )
    has = deg > 0
    avg = np.where(has[:, None], acc / np.maximum(deg, 1)[:, None], v)
    return np.asarray(has & (np.einsum("ij,ij->i", avg - v, nrm) > lam))


def damped_laplacian(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    f_s: float = DEFAULT_F_S,
    f_l: float = DEFAULT_F_L,
    lam: float = DEFAULT_LAMBDA,
    topology: EdgeTopology | None = None,
    normals: np.ndarray | None = None,
) -> tuple[sp.csr_matrix, np.ndarray]:
    """Eq. 5: the cotangent Laplacian with every edge weight multiplied by ``γ``.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    f_s : float
        ``γ`` of an edge with a concave end vertex.
    f_l : float
        ``γ`` of every other edge.
    lam : float
        Concavity threshold of Eq. 6.
    topology : EdgeTopology, optional
    normals : (n, 3) float64, optional

    Returns
    -------
    L : (n, n) csr_matrix
        ``L_ij = -γ_ij (cot α + cot β) / 2``, rows summing to zero (Eq. 3).
    concave : (n,) bool
    """
    if not (f_s > 0 and f_l > 0):
        raise ValueError(f"f_s and f_l must be positive, got {f_s} and {f_l}")
    v, f = check_mesh_arrays(vertices, faces)
    topo = edge_topology(f, len(v)) if topology is None else topology
    concave = concave_vertices(v, f, normals=normals, lam=lam, topology=topo)
    w = edge_cotan_weights(v, f, topology=topo)
    i, j = topo.edges[:, 0], topo.edges[:, 1]
    gamma = np.where(concave[i] | concave[j], f_s, f_l)
    return laplacian_from_edge_weights(gamma * w, topo.edges, len(v)), concave


def solve_local_field(
    L: sp.csr_matrix,
    region: np.ndarray,
    constrained: np.ndarray,
    values: np.ndarray,
    weight: float = DEFAULT_WEIGHT,
) -> np.ndarray:
    """Least-squares harmonic field on a region of the mesh (Eq. 2, 8, 9).

    The region's own Laplacian (its edges, rows summing to zero) is used, so its rim
    is a free (natural) boundary like the scan's border in the whole-mesh system;
    inside the region the field is what the whole-mesh field would be where the
    region is large enough to hold the constraints' influence.

    Parameters
    ----------
    L : (n, n) csr_matrix
        The (damped) Laplacian of the whole mesh.
    region : (r,) int
        Sorted, unique vertex ids of the region.
    constrained : (c,) int
        Constrained vertex ids (each must lie in ``region``; repeats add up).
    values : (c,) float
        Their target values.
    weight : float
        ``w`` of Eq. 8–9.

    Returns
    -------
    phi : (r,) float64
        The field on ``region``, in its order.
    """
    region = np.asarray(region, dtype=np.int64)
    cons = np.asarray(constrained, dtype=np.int64)
    vals = np.asarray(values, dtype=np.float64)
    if cons.shape != vals.shape or cons.ndim != 1 or cons.size == 0:
        raise ValueError("constrained and values must be non-empty (c,) arrays of the same length")
    n = L.shape[0]
    pos = np.full(n, -1, dtype=np.int64)
    pos[region] = np.arange(len(region))
    if (pos[cons] < 0).any():
        raise ValueError("every constrained vertex must lie in the region")
    # the region's own Laplacian: edges inside it, rows summing to zero (a free,
    # natural boundary at its rim, as the scan's border has in the whole-mesh L)
    sub = L[region][:, region].tocsr()
    sub.setdiag(0.0)
    sub.eliminate_zeros()
    Lr = (sub - sp.diags(np.asarray(sub.sum(axis=1)).ravel())).tocsr()
    ci = pos[cons]
    w2 = weight * weight
    cc = sp.csr_matrix((np.full(len(ci), w2), (ci, ci)), shape=(len(region), len(region)))
    rhs = np.bincount(ci, weights=w2 * vals, minlength=len(region))
    M = (Lr.T @ Lr).tocsr()
    # a whisper of Tikhonov regularisation keeps parts no row reaches (isolated rim
    # vertices) at 0 instead of making the system singular
    eps = 1e-10 * max(float(np.abs(M.diagonal()).max(initial=0.0)), 1.0)
    M = (M + cc + sp.identity(len(region), format="csr") * eps).tocsc()
    # SPD: SuperLU in symmetric mode (no pivoting, minimum degree on A + A^T) is
    # ~25x faster here than its default unsymmetric mode
    lu = spla.splu(
        M, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True}
    )
    phi = lu.solve(rhs)
    return np.asarray(phi, dtype=np.float64)


def cluster_mesh(
    vertices: np.ndarray, faces: np.ndarray, size: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertex clustering on a voxel grid: a coarser mesh of the same surface.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    size : float
        Voxel edge in mesh units.

    Returns
    -------
    cluster : (n,) int64
        Coarse vertex of each fine vertex.
    coarse_vertices : (c, 3) float64
        Mean position of each cluster.
    coarse_faces : (q, 3) int64
        Fine faces whose corners fall in three different clusters, deduplicated,
        winding kept.
    """
    if not size > 0:
        raise ValueError(f"size must be positive, got {size}")
    v, f = check_mesh_arrays(vertices, faces)
    key = np.floor((v - v.min(axis=0)) / size).astype(np.int64)
    # one integer per voxel, in the lexicographic order of (kx, ky, kz): the same
    # numbering as np.unique(key, axis=0), several times faster
    dims = key.max(axis=0) + 1
    flat = (key[:, 0] * dims[1] + key[:, 1]) * dims[2] + key[:, 2]
    _, cluster = np.unique(flat, return_inverse=True)
    cluster = cluster.ravel()
    c = int(cluster.max()) + 1
    cnt = np.bincount(cluster, minlength=c).astype(np.float64)
    cv = (
        np.stack([np.bincount(cluster, weights=v[:, k], minlength=c) for k in range(3)], axis=1)
        / cnt[:, None]
    )
    cf = cluster[f]
    ok = (cf[:, 0] != cf[:, 1]) & (cf[:, 1] != cf[:, 2]) & (cf[:, 0] != cf[:, 2])
    cf = cf[ok]
    # dedupe faces regardless of rotation, keeping the first winding
    sc = np.sort(cf, axis=1)
    if c < 2**20:  # one int64 key per face (first occurrence kept, as by rows)
        _, first = np.unique((sc[:, 0] * c + sc[:, 1]) * c + sc[:, 2], return_index=True)
    else:
        _, first = np.unique(sc, axis=0, return_index=True)
    return cluster, cv, cf[np.sort(first)]
