"""Max-flow min-cut refinement of the tooth boundaries (paper 000 §3.3, Eq. 9-13).

For every tooth ``i`` the preliminary region ``M_i`` (back-projected, shrunk inside
the true tooth) is grown outward over gum-labelled vertices by a geodesic band,
giving ``M_i'``.  The fuzzy region ``M_fi = (M_i' - M_i) ∪ ∂M_i`` (Eq. 9) becomes a
graph on its vertices and mesh edges; the source ``s`` is tied with infinite
capacity to ``∂M_i`` (the vertices of ``M_i`` next to the band) and the sink ``t``
to ``∂M_i'`` (band vertices next to anything outside ``M_i'``: far gum or another
tooth).  The minimum s-t cut over the edge capacities splits the band: the
source side joins the tooth.

Capacities
----------
``"curvature"`` (default, paper 000 Eq. 12-13)::

    Cur'(v)  = 255 (tanh(H_v) + 1) / 2                       (Eq. 6)
    Cur(i,j) = N_e (Cur'(i) + Cur'(j)) / sum_{edges of M_fi} (Cur'(i) + Cur'(j))
    Cap(i,j) = Cur(i,j) * ||l_ij||**2

so edges in concave (negative mean curvature) creases are cheap to cut.

``"fcc"`` (Katz & Tal's fuzzy clustering and cuts, paper 000 Eq. 10-11)::

    AngDist(a) = eta (1 - cos a),   eta = 1 (concave), 0.1 (convex)
    Cap(i,j)   = 1 / (1 + AngDist(a_ij) / avg(AngDist))

with ``a_ij`` the dihedral angle between the normals of the two faces of edge
``ij``.  The paper's text prints Eq. 11 as ``eta cos(1 - a)``, a transcription
slip; we use Katz & Tal's original ``eta (1 - cos a)``.

Conflicts and clean-up
----------------------
A band grows only into gum vertices, never into another tooth's preliminary
region.  Where two teeth's cuts claim the same gum vertex, the tooth whose
preliminary region is geodesically nearer wins.  Finally every tooth keeps only
the connected pieces that touch its preliminary region; the rest become gum.

``scipy.sparse.csgraph.maximum_flow`` (Dinic) needs integer capacities: the float
capacities are scaled so that their sum stays below 2**30 (no int32 overflow) and
clipped to at least 1; the infinite terminal edges get that sum + 1.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order, connected_components, dijkstra, maximum_flow

from toothseg.errors import InvalidMeshError, ToothSegError

__all__ = ["refine", "mesh_edges", "edge_capacities", "DEFAULT_BAND_MM"]

#: default width of the outward fuzzy band in mm (tuned by benchmarks/bench_refine.py)
DEFAULT_BAND_MM = 4.0

_INT_BUDGET = 2**30


def _check_inputs(
    vertices: np.ndarray, faces: np.ndarray, instances: np.ndarray, curvature: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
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
    inst = np.asarray(instances)
    if inst.shape != (n,):
        raise ToothSegError(f"instances must have shape ({n},), got {inst.shape}")
    if inst.size and not np.issubdtype(inst.dtype, np.integer):
        raise ToothSegError(f"instances must be integers, got dtype {inst.dtype}")
    if inst.size and inst.min() < 0:
        raise ToothSegError("instances must be >= 0 (0 = gum)")
    cur = np.asarray(curvature, dtype=np.float64)
    if cur.shape != (n,):
        raise ToothSegError(f"curvature must have shape ({n},), got {cur.shape}")
    if not np.isfinite(cur).all():
        raise ToothSegError("curvature contains NaN or infinite values")
    return v, f, inst.astype(np.int64), cur


def mesh_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique undirected edges and, for each, its (up to) two incident faces.

    Parameters
    ----------
    faces : (m, 3) int64

    Returns
    -------
    edges : (e, 2) int64
        Sorted vertex pairs.
    edge_faces : (e, 2) int64
        Two incident faces per edge, ``-1`` for a border edge (for non-manifold
        edges two arbitrary incident faces).
    """
    f = np.asarray(faces, dtype=np.int64)
    m = f.shape[0]
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    fid = np.tile(np.arange(m), 3)
    key = e[:, 0] * (int(f.max()) + 1) + e[:, 1]
    order = np.argsort(key, kind="stable")
    key_s = key[order]
    first = np.ones(len(key_s), bool)
    first[1:] = key_s[1:] != key_s[:-1]
    start = np.flatnonzero(first)
    edges = e[order[start]]
    count = np.diff(np.append(start, len(key_s)))
    ef = np.full((len(start), 2), -1, np.int64)
    ef[:, 0] = fid[order[start]]
    two = count >= 2
    ef[two, 1] = fid[order[start[two] + 1]]
    return edges, ef


def _face_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.where(ln > 0, ln, 1.0)


def _fcc_angular_distance(v: np.ndarray, f: np.ndarray, edges: np.ndarray, ef: np.ndarray) -> np.ndarray:
    """Katz-Tal angular distance ``eta (1 - cos a)`` per edge (0 on border edges)."""
    out = np.zeros(len(edges))
    inner = ef[:, 1] >= 0
    f0, f1 = ef[inner, 0], ef[inner, 1]
    nrm = _face_normals(v, f)
    cosa = np.clip(np.einsum("ij,ij->i", nrm[f0], nrm[f1]), -1.0, 1.0)
    # concave if the far vertex of face 1 lies on the normal side of face 0
    far = f[f1].copy()
    e_in = edges[inner]
    is_edge_vertex = (far == e_in[:, :1]) | (far == e_in[:, 1:2])
    far_v = far[np.arange(len(far)), np.argmin(is_edge_vertex, axis=1)]
    side = np.einsum("ij,ij->i", v[far_v] - v[e_in[:, 0]], nrm[f0])
    eta = np.where(side > 0, 1.0, 0.1)
    out[inner] = eta * (1.0 - cosa)
    return out


def edge_capacities(
    vertices: np.ndarray,
    faces: np.ndarray,
    edges: np.ndarray,
    edge_faces: np.ndarray,
    curvature: np.ndarray,
    capacity: str,
    region_edges: np.ndarray,
) -> np.ndarray:
    """Float capacity of the selected edges (paper 000 Eq. 10-13).

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    edges, edge_faces : from :func:`mesh_edges`
    curvature : (n,) float64
        Signed mean curvature in 1/mm.
    capacity : {"curvature", "fcc"}
    region_edges : (r,) int64
        Indices into ``edges`` of the edges of one fuzzy region ``M_fi``; the
        normalisations (``N_e / sum``, ``avg(AngDist)``) run over these.

    Returns
    -------
    (r,) float64, positive.
    """
    e = edges[region_edges]
    if capacity == "curvature":
        cur = 255.0 * (np.tanh(curvature) + 1.0) / 2.0
        c = cur[e[:, 0]] + cur[e[:, 1]]
        total = c.sum()
        curij = len(c) * c / total if total > 0 else np.ones(len(c))
        l2 = np.sum((vertices[e[:, 0]] - vertices[e[:, 1]]) ** 2, axis=1)
        return curij * l2
    if capacity == "fcc":
        ad = _fcc_angular_distance(vertices, faces, e, edge_faces[region_edges])
        avg = ad.mean() if len(ad) else 0.0
        if avg <= 0:
            return np.ones(len(ad))
        return 1.0 / (1.0 + ad / avg)
    raise ToothSegError(f"capacity must be 'curvature' or 'fcc', got {capacity!r}")


def _min_cut_source_side(
    n_nodes: int, ei: np.ndarray, ej: np.ndarray, cap: np.ndarray, src: np.ndarray, snk: np.ndarray
) -> np.ndarray:
    """Boolean mask of the nodes on the source side of a minimum s-t cut.

    ``ei, ej, cap`` are undirected edges between local nodes ``0..n_nodes-1``;
    ``src`` / ``snk`` are tied to the super source / sink with infinite capacity.
    """
    s, t = n_nodes, n_nodes + 1
    cmax = float(cap.max()) if len(cap) else 1.0
    scale = min(1e6 / cmax, (_INT_BUDGET / 4) / max(float(cap.sum()), 1e-300))
    ci = np.maximum(1, np.rint(cap * scale)).astype(np.int64)
    inf = int(min(ci.sum() + 1, _INT_BUDGET))
    rows = np.concatenate([ei, ej, np.full(len(src), s), snk])
    cols = np.concatenate([ej, ei, src, np.full(len(snk), t)])
    data = np.concatenate([ci, ci, np.full(len(src) + len(snk), inf)]).astype(np.int32)
    g = sp.csr_matrix((data, (rows, cols)), shape=(n_nodes + 2, n_nodes + 2))
    g.sum_duplicates()
    g.data = np.minimum(g.data.astype(np.int64), _INT_BUDGET).astype(np.int32)
    res = maximum_flow(g, s, t, method="dinic")
    flow = res.flow.tocsr()
    resid = (g - flow).tocsr()
    resid.data = (resid.data > 0).astype(np.int8)
    resid.eliminate_zeros()
    reach = breadth_first_order(resid, s, directed=True, return_predecessors=False)
    side = np.zeros(n_nodes + 2, bool)
    side[reach] = True
    return side[:n_nodes]


def _band_distance(
    adj_len: sp.csr_matrix,
    seeds: np.ndarray,
    limit: float,
) -> np.ndarray:
    """Multi-source Dijkstra distance from ``seeds``, inf beyond ``limit``."""
    d = dijkstra(adj_len, directed=True, indices=seeds, min_only=True, limit=limit)
    return np.asarray(d)


def refine(
    vertices: np.ndarray,
    faces: np.ndarray,
    instances: np.ndarray,
    curvature: np.ndarray,
    capacity: str = "curvature",
    band_mm: float | None = None,
    band_rings: int | None = None,
    inward_mm: float = 0.0,
) -> np.ndarray:
    """Refine the tooth boundaries by a max-flow min-cut per tooth.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    instances : (n,) int
        Preliminary instance per vertex: 0 = gum, 1..k = teeth (ids need not be
        contiguous).  Each tooth's region is assumed to lie inside the true tooth.
    curvature : (n,) float64
        Signed mean curvature (1/mm), negative in concave creases.
    capacity : {"curvature", "fcc"}
        Edge capacity: paper 000 Eq. 12-13, or FCC Eq. 10-11 (see module docstring).
    band_mm : float, optional
        Geodesic width of the outward fuzzy band (default :data:`DEFAULT_BAND_MM`).
    band_rings : int, optional
        Width of the band in edge rings instead of mm (overrides ``band_mm``).
    inward_mm : float
        Also let the cut move up to this far *inside* the preliminary region (a
        two-sided band, for masks that spill onto the gum).  0 follows the paper.

    Returns
    -------
    (n,) int32
        Refined instance per vertex, same ids as the input; every vertex has
        exactly one label and teeth do not overlap.
    """
    v, f, inst, cur = _check_inputs(vertices, faces, instances, curvature)
    if capacity not in ("curvature", "fcc"):
        raise ToothSegError(f"capacity must be 'curvature' or 'fcc', got {capacity!r}")
    if band_rings is not None:
        if int(band_rings) < 1:
            raise ToothSegError(f"band_rings must be >= 1, got {band_rings}")
    width = DEFAULT_BAND_MM if band_mm is None else float(band_mm)
    if not width > 0:
        raise ToothSegError(f"band_mm must be positive, got {band_mm}")
    if not inward_mm >= 0:
        raise ToothSegError(f"inward_mm must be >= 0, got {inward_mm}")
    n = v.shape[0]
    out = inst.astype(np.int32).copy()
    teeth = np.unique(inst[inst > 0])
    if len(teeth) == 0:
        return out

    edges, ef = mesh_edges(f)
    a, b = edges[:, 0], edges[:, 1]
    length = np.linalg.norm(v[a] - v[b], axis=1)
    step = np.ones_like(length) if band_rings is not None else np.maximum(length, 1e-12)
    limit = float(band_rings) if band_rings is not None else width
    gum = inst == 0
    # directed growth graph: gum <-> gum and tooth -> gum only
    ga = np.concatenate([a, b])
    gb = np.concatenate([b, a])
    gl = np.concatenate([step, step])
    keep = gum[gb]
    grow = sp.csr_matrix((gl[keep], (ga[keep], gb[keep])), shape=(n, n))
    both = sp.csr_matrix((np.concatenate([step, step]), (ga, gb)), shape=(n, n))

    best = np.full(n, np.inf)
    claim = np.zeros(n, np.int32)
    tooth_of = out.copy()  # preliminary labels, shrunk below if inward_mm > 0
    for tooth in teeth.tolist():
        mi = inst == tooth
        core = mi
        if inward_mm > 0:
            inner = sp.csr_matrix(both.multiply(mi[:, None]).multiply(mi[None, :]))
            rim = np.flatnonzero(mi & (np.asarray(both.multiply(~mi[None, :]).sum(axis=1)).ravel() > 0))
            if len(rim):
                din = _band_distance(inner, rim, float(inward_mm) + 1e-9)
                core = mi & ~np.isfinite(din)
            if not core.any():
                core = mi
        # seeds: vertices of M_i adjacent to gum
        nb_gum = np.asarray(grow[np.flatnonzero(mi)].sum(axis=1)).ravel() > 0
        seeds = np.flatnonzero(mi)[nb_gum]
        if len(seeds) == 0:
            continue
        dist = _band_distance(grow, seeds, limit)
        band = gum & np.isfinite(dist) & (dist > 0)
        band |= mi & ~core
        if not band.any():
            continue
        # nodes of M_fi: band plus the vertices of the core next to the band
        on_band_edge = band[a] | band[b]
        touch = np.zeros(n, bool)
        touch[a[on_band_edge]] = True
        touch[b[on_band_edge]] = True
        src_mask = touch & core
        inside = band | core  # M_i'
        outside_nb = np.zeros(n, bool)
        crossing = inside[a] != inside[b]
        outside_nb[a[crossing & inside[a]]] = True
        outside_nb[b[crossing & inside[b]]] = True
        snk_mask = band & outside_nb
        nodes_mask = band | src_mask
        nodes = np.flatnonzero(nodes_mask)
        local = np.full(n, -1, np.int64)
        local[nodes] = np.arange(len(nodes))
        sel = np.flatnonzero(nodes_mask[a] & nodes_mask[b] & on_band_edge)
        if len(sel) == 0:
            continue
        cap = edge_capacities(v, f, edges, ef, cur, capacity, sel)
        src = local[np.flatnonzero(src_mask)]
        snk = local[np.flatnonzero(snk_mask & ~src_mask)]
        if len(snk) == 0:
            side = np.ones(len(nodes), bool)
        else:
            side = _min_cut_source_side(len(nodes), local[a[sel]], local[b[sel]], cap, src, snk)
        won = np.zeros(n, bool)
        won[nodes[side]] = True
        won &= band
        lost = band & ~won & mi  # inward part cut away from the tooth
        tooth_of[lost] = 0
        dgum = np.where(mi, 0.0, dist)
        take = won & ~mi & (dgum < best)
        claim[take] = tooth
        best[take] = dgum[take]
    res = tooth_of.copy()
    res[claim > 0] = claim[claim > 0]
    return _drop_fragments(res, inst, a, b, n)


def _drop_fragments(labels: np.ndarray, prelim: np.ndarray, a: np.ndarray, b: np.ndarray, n: int) -> np.ndarray:
    """Keep, per tooth, only the connected pieces that touch its preliminary region."""
    same = (labels[a] == labels[b]) & (labels[a] > 0)
    g = sp.csr_matrix((np.ones(int(same.sum()), np.int8), (a[same], b[same])), shape=(n, n))
    _, comp = connected_components(g, directed=False)
    good = np.zeros(comp.max() + 1, bool)
    anchor = (labels > 0) & (labels == prelim)
    good[comp[anchor]] = True
    out = labels.copy()
    out[(labels > 0) & ~good[comp]] = 0
    return out.astype(np.int32)
