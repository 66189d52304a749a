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

Face level
----------
:func:`refine_faces` runs the same cut on the dual graph (nodes = faces, arcs
between faces sharing a mesh edge, capacity = the Eq. 12-13 / FCC term of that
shared edge), so the boundary lands on mesh edges like the ground truth's
per-face labels.  On the real-scan oracle (benchmarks/bench_refine.py) it beats
the vertex cut by about 0.8 points of Eq. 14 accuracy and halves the DCD; the
vertex cut cannot beat the vertex-label ceiling (~99 %).
:func:`vertex_labels_from_face_labels` gives vertex labels by the Teeth3DS rule.

``scipy.sparse.csgraph.maximum_flow`` (Dinic) needs integer capacities: the float
capacities are scaled so that their sum stays below 2**30 (no int32 overflow) and
clipped to at least 1; the infinite terminal edges get that sum + 1.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order, connected_components, dijkstra, maximum_flow

from toothseg.errors import InvalidMeshError
from toothseg.geometry.labels import face_labels_from_vertex_labels
from toothseg.geometry.topology import DualGraph, dual_graph, face_areas, face_normals
from toothseg.types import check_mesh_arrays

__all__ = [
    "refine_faces",
    "edge_capacities",
    "DEFAULT_FACE_BAND_MM",
]

_INT_BUDGET = 2**30


def _check_inputs(
    vertices: np.ndarray, faces: np.ndarray, instances: np.ndarray, curvature: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    v, f = check_mesh_arrays(vertices, faces)
    n = v.shape[0]
    inst = np.asarray(instances)
    if inst.shape != (n,):
        raise ValueError(f"instances must have shape ({n},), got {inst.shape}")
    if inst.size and not np.issubdtype(inst.dtype, np.integer):
        raise ValueError(f"instances must be integers, got dtype {inst.dtype}")
    if inst.size and inst.min() < 0:
        raise ValueError("instances must be >= 0 (0 = gum)")
    cur = np.asarray(curvature, dtype=np.float64)
    if cur.shape != (n,):
        raise ValueError(f"curvature must have shape ({n},), got {cur.shape}")
    if not np.isfinite(cur).all():
        raise ValueError("curvature contains NaN or infinite values")
    return v, f, inst.astype(np.int64), cur


def _fcc_angular_distance(
    v: np.ndarray, f: np.ndarray, edges: np.ndarray, ef: np.ndarray
) -> np.ndarray:
    """Katz-Tal angular distance ``eta (1 - cos a)`` per edge (0 on border edges)."""
    out = np.zeros(len(edges))
    inner = ef[:, 1] >= 0
    f0, f1 = ef[inner, 0], ef[inner, 1]
    nrm = face_normals(v, f)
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
        result: np.ndarray = curij * l2
        return result
    if capacity == "fcc":
        ad = _fcc_angular_distance(vertices, faces, e, edge_faces[region_edges])
        avg = ad.mean() if len(ad) else 0.0
        if avg <= 0:
            return np.ones(len(ad))
        fcc: np.ndarray = 1.0 / (1.0 + ad / avg)
        return fcc
    raise ValueError(f"capacity must be 'curvature' or 'fcc', got {capacity!r}")


def _pymaxflow() -> object | None:
    """PyMaxflow (Boykov–Kolmogorov), when installed and not disabled by
    ``TOOTHSEG_MAXFLOW=scipy``: an optional speed-up of the cuts (the ``fast`` extra).
    """
    import os

    if os.environ.get("TOOTHSEG_MAXFLOW", "").lower() == "scipy":
        return None
    try:
        import maxflow
    except ImportError:
        return None
    module: object = maxflow
    return module


def _min_cut_source_side(
    n_nodes: int, ei: np.ndarray, ej: np.ndarray, cap: np.ndarray, src: np.ndarray, snk: np.ndarray
) -> np.ndarray:
    """Boolean mask of the nodes on the source side of a minimum s-t cut.

    ``ei, ej, cap`` are undirected edges between local nodes ``0..n_nodes-1``;
    ``src`` / ``snk`` are tied to the super source / sink with infinite capacity.
    Capacities are scaled to integers.  With PyMaxflow installed the cut is computed
    by Boykov–Kolmogorov (several times faster on these band graphs), else by scipy's
    Dinic; both return a minimum cut (where several exist, nodes tied to neither side
    may fall differently).
    """
    s, t = n_nodes, n_nodes + 1
    cmax = float(cap.max()) if len(cap) else 1.0
    scale = min(1e6 / cmax, (_INT_BUDGET / 4) / max(float(cap.sum()), 1e-300))
    ci = np.maximum(1, np.rint(cap * scale)).astype(np.int64)
    inf = int(min(ci.sum() + 1, _INT_BUDGET))
    mf = _pymaxflow()
    if mf is not None:
        g_bk = mf.Graph[int](n_nodes, len(ci))  # type: ignore[attr-defined]
        nodes = g_bk.add_nodes(n_nodes)
        g_bk.add_edges(ei.astype(np.int32), ej.astype(np.int32), ci, ci)
        tsrc = np.zeros(n_nodes, np.int64)
        tsnk = np.zeros(n_nodes, np.int64)
        tsrc[src] = inf
        tsnk[snk] = inf
        g_bk.add_grid_tedges(np.asarray(nodes), tsrc, tsnk)
        g_bk.maxflow()
        return ~np.asarray(g_bk.get_grid_segments(np.asarray(nodes)), dtype=bool)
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


# The same cut on the DUAL graph: nodes are faces, arcs join faces that share a
# mesh edge, and the capacity of an arc is the paper's edge term evaluated on that
# shared edge.  The cut then runs exactly along mesh edges, as the ground truth
# (per-face labels) does.

#: default width of the outward fuzzy band of :func:`refine_faces` in mm (tuned on 007-011)
DEFAULT_FACE_BAND_MM = 4.0


def _arc_capacities(
    capacity: str,
    cs: np.ndarray | None,
    l2: np.ndarray | None,
    ad: np.ndarray | None,
    arcs: np.ndarray,
) -> np.ndarray:
    """Eq. 12-13 (or FCC Eq. 10-11) on the selected dual arcs, normalised over them."""
    if capacity == "curvature":
        assert cs is not None and l2 is not None
        c = cs[arcs]
        total = c.sum()
        curij = len(c) * c / total if total > 0 else np.ones(len(c))
        return np.asarray(curij * l2[arcs])
    assert ad is not None
    a = ad[arcs]
    avg = a.mean() if len(a) else 0.0
    if avg <= 0:
        return np.ones(len(a))
    return np.asarray(1.0 / (1.0 + a / avg))


def _local_arcs(
    nodes: np.ndarray, local: np.ndarray, g: DualGraph
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Directed arcs among ``nodes`` (both directions): local row, local col, arc id."""
    nb = g.nbr[nodes]
    ok = nb >= 0
    lc = np.where(ok, local[np.where(ok, nb, 0)], -1)
    ok &= lc >= 0
    rows = np.broadcast_to(np.arange(len(nodes))[:, None], nb.shape)[ok]
    return rows, lc[ok], g.arc_of[nodes][ok]


def _fill_spikes(lab: np.ndarray, nbr: np.ndarray, rounds: int = 3) -> np.ndarray:
    """A face whose three neighbours all carry one other label takes that label."""
    out = lab.copy()
    full = (nbr >= 0).all(axis=1)
    idx = np.flatnonzero(full)
    nb = nbr[idx]
    for _ in range(rounds):
        ln = out[nb]
        flip = (ln[:, 0] == ln[:, 1]) & (ln[:, 1] == ln[:, 2]) & (ln[:, 0] != out[idx])
        if not flip.any():
            break
        out[idx[flip]] = ln[flip, 0]
    return out


def _drop_face_fragments(labels: np.ndarray, prelim: np.ndarray, g: DualGraph) -> np.ndarray:
    """Keep, per tooth, only the face-connected pieces that touch its preliminary region."""
    m = g.n_faces
    same = (labels[g.fa] == labels[g.fb]) & (labels[g.fa] > 0)
    adj = sp.csr_matrix((np.ones(int(same.sum()), np.int8), (g.fa[same], g.fb[same])), shape=(m, m))
    _, comp = connected_components(adj, directed=False)
    good = np.zeros(int(comp.max()) + 1, bool)
    good[comp[(labels > 0) & (labels == prelim)]] = True
    out = labels.copy()
    out[(labels > 0) & ~good[comp]] = 0
    return out


def refine_faces(
    vertices: np.ndarray,
    faces: np.ndarray,
    instances: np.ndarray,
    curvature: np.ndarray,
    capacity: str = "curvature",
    band_mm: float | None = None,
    band_rings: int | None = None,
    inward_mm: float = 0.0,
    *,
    on: str = "auto",
    smooth: bool = True,
    graph: DualGraph | None = None,
) -> np.ndarray:
    """Refine the tooth boundaries by a max-flow min-cut per tooth on the DUAL graph.

    Like :func:`refine`, but the nodes are faces and the cut runs along mesh
    edges: an arc joins two faces sharing an edge ``(i, j)`` and its capacity is
    Eq. 12-13 on that edge, ``Cur(i,j) ||l_ij||^2`` with ``Cur'`` of the edge's two
    endpoints normalised over the arcs of the fuzzy region (``"fcc"``: Eq. 10-11
    with the dihedral angle of that edge).  The band grows over gum faces up to
    ``band_mm`` (centroid-to-centroid geodesic) from the preliminary region; the
    source is tied to the preliminary faces next to the band, the sink to band
    faces next to anything outside ``M_i'``.  Faces claimed by two teeth go to the
    geodesically nearer preliminary region; each tooth keeps only the pieces that
    touch its preliminary region; with ``smooth`` a face whose three neighbours
    all carry another label takes that label.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    instances : (n,) or (m,) int
        Preliminary instances per vertex (turned into faces by the Eq. 14
        majority vote) or per face; 0 = gum.
    curvature : (n,) float64
        Signed mean curvature per vertex (1/mm).
    capacity : {"curvature", "fcc"}
    band_mm : float, optional
        Band width in mm (default :data:`DEFAULT_FACE_BAND_MM`).
    band_rings : int, optional
        Band width in face rings instead (overrides ``band_mm``).
    inward_mm : float
        Also let the cut move up to this far inside the preliminary region.
    on : {"auto", "vertices", "faces"}
        What ``instances`` is given on; "auto" decides by length (raises if
        ``n == m``).
    smooth : bool
        Fill one-face holes and spikes at the end.
    graph : DualGraph, optional
        Precomputed :func:`dual_graph` of the mesh, for reuse.

    Returns
    -------
    (m,) int32
        Refined instance per face, same ids as the input; every face has exactly
        one label.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0:
        raise InvalidMeshError(f"faces must have shape (m, 3) with m > 0, got {f.shape}")
    n, m = v.shape[0] if v.ndim == 2 else -1, f.shape[0]
    inst_in = np.asarray(instances)
    if on == "auto":
        if n == m and inst_in.shape == (n,):
            raise ValueError(
                "instances length matches both n and m; pass on='vertices' or on='faces'"
            )
        on = "faces" if inst_in.shape == (m,) else "vertices"
    if on not in ("vertices", "faces"):
        raise ValueError(f"on must be 'auto', 'vertices' or 'faces', got {on!r}")
    if on == "faces":
        if inst_in.shape != (m,):
            raise ValueError(f"face instances must have shape ({m},), got {inst_in.shape}")
        v, f, _, cur = _check_inputs(v, f, np.zeros(len(v), np.int64), curvature)
        if inst_in.size and not np.issubdtype(inst_in.dtype, np.integer):
            raise ValueError(f"instances must be integers, got dtype {inst_in.dtype}")
        if inst_in.min() < 0:
            raise ValueError("instances must be >= 0 (0 = gum)")
        pre = inst_in.astype(np.int64)
    else:
        v, f, inst_v, cur = _check_inputs(v, f, inst_in, curvature)
        pre = face_labels_from_vertex_labels(f, inst_v).astype(np.int64)
    if capacity not in ("curvature", "fcc"):
        raise ValueError(f"capacity must be 'curvature' or 'fcc', got {capacity!r}")
    if band_rings is not None and int(band_rings) < 1:
        raise ValueError(f"band_rings must be >= 1, got {band_rings}")
    width = DEFAULT_FACE_BAND_MM if band_mm is None else float(band_mm)
    if not width > 0:
        raise ValueError(f"band_mm must be positive, got {band_mm}")
    if not inward_mm >= 0:
        raise ValueError(f"inward_mm must be >= 0, got {inward_mm}")
    out = pre.astype(np.int32)
    teeth = np.unique(pre[pre > 0])
    if len(teeth) == 0:
        return out
    g = dual_graph(v, f) if graph is None else graph
    if g.n_faces != m:
        raise ValueError(f"graph has {g.n_faces} faces, the mesh {m}")

    # per-arc terms, computed once for all teeth
    cs = l2 = ad = None
    if capacity == "curvature":
        enc = 255.0 * (np.tanh(cur) + 1.0) / 2.0
        cs = enc[g.ea] + enc[g.eb]
        l2 = np.sum((v[g.ea] - v[g.eb]) ** 2, axis=1)
    else:
        e2 = np.stack([g.ea, g.eb], axis=1)
        ad = _fcc_angular_distance(v, f, e2, np.stack([g.fa, g.fb], axis=1))
    step = np.ones_like(g.step) if band_rings is not None else np.maximum(g.step, 1e-12)
    limit = float(band_rings) if band_rings is not None else width

    gum = pre == 0
    has_nbr = g.nbr >= 0
    nb_lab = np.where(has_nbr, pre[np.where(has_nbr, g.nbr, 0)], -1)
    seed_all = np.flatnonzero(~gum & (nb_lab == 0).any(axis=1))
    # one multi-source Dijkstra over the gum (arcs into gum faces only) gives every
    # gum face within the band of some tooth, and its nearest tooth ("owner")
    owner = np.full(m, -1, np.int64)
    owner[~gum] = pre[~gum]
    if len(seed_all):
        into_b, into_a = gum[g.fb], gum[g.fa]
        grow = sp.csr_matrix(
            (
                np.concatenate([step[into_b], step[into_a]]),
                (
                    np.concatenate([g.fa[into_b], g.fb[into_a]]),
                    np.concatenate([g.fb[into_b], g.fa[into_a]]),
                ),
            ),
            shape=(m, m),
        )
        _, _, srcs = dijkstra(
            grow,
            directed=True,
            indices=seed_all,
            min_only=True,
            limit=limit,
            return_predecessors=True,
        )
        reached = gum & (srcs >= 0)
        owner[reached] = pre[srcs[reached]]
    # teeth whose owned areas touch: the band of a tooth is searched in its own area
    # and its neighbours' (a geodesic band cannot reach further without crossing them)
    oa, ob = owner[g.fa], owner[g.fb]
    touch = (oa != ob) & (oa > 0) & (ob > 0)
    tid = np.searchsorted(teeth, np.stack([oa[touch], ob[touch]], axis=1))
    near = np.eye(len(teeth), dtype=bool)
    near[tid[:, 0], tid[:, 1]] = True
    near[tid[:, 1], tid[:, 0]] = True
    band_pool = np.flatnonzero(gum & (owner > 0))
    pool_tid = np.searchsorted(teeth, owner[band_pool])
    porder = np.argsort(pool_tid, kind="stable")
    band_pool, pool_tid = band_pool[porder], pool_tid[porder]
    pool_at = np.searchsorted(pool_tid, np.arange(len(teeth) + 1))
    seed_tid = np.searchsorted(teeth, pre[seed_all])
    sorder = np.argsort(seed_tid, kind="stable")
    seed_all, seed_tid = seed_all[sorder], seed_tid[sorder]
    seed_at = np.searchsorted(seed_tid, np.arange(len(teeth) + 1))
    mi_order = np.argsort(pre, kind="stable")
    mi_at = np.asarray(np.searchsorted(pre[mi_order], np.r_[teeth, teeth[-1] + 1]))

    local = np.full(m, -1, np.int64)
    in_band = np.zeros(m, bool)
    best = np.full(m, np.inf)
    claim = np.zeros(m, np.int32)
    tooth_of = out.copy()
    for t_i, tooth in enumerate(teeth.tolist()):
        seeds = seed_all[seed_at[t_i] : seed_at[t_i + 1]]
        inner_idx = np.zeros(0, np.int64)
        if inward_mm > 0:
            mi_idx = mi_order[mi_at[t_i] : mi_at[t_i + 1]]
            rim = mi_idx[((nb_lab[mi_idx] != tooth) & (nb_lab[mi_idx] >= 0)).any(axis=1)]
            if len(rim):
                local[mi_idx] = np.arange(len(mi_idx))
                r, c, arc = _local_arcs(mi_idx, local, g)
                adj = sp.csr_matrix((step[arc], (r, c)), shape=(len(mi_idx), len(mi_idx)))
                din = dijkstra(
                    adj,
                    directed=True,
                    indices=local[rim],
                    min_only=True,
                    limit=float(inward_mm) + 1e-9,
                )
                local[mi_idx] = -1
                close = np.isfinite(din)
                if not close.all():
                    inner_idx = mi_idx[close]
        if len(seeds) == 0 and len(inner_idx) == 0:
            continue
        band_idx = inner_idx
        dist_band = np.zeros(len(inner_idx))
        if len(seeds):
            cand = np.concatenate(
                [band_pool[pool_at[j] : pool_at[j + 1]] for j in np.flatnonzero(near[t_i])]
            )
            nodes = np.concatenate([seeds, cand])
            local[nodes] = np.arange(len(nodes))
            r, c, arc = _local_arcs(nodes, local, g)
            local[nodes] = -1
            into_gum = c >= len(seeds)
            adj = sp.csr_matrix(
                (step[arc[into_gum]], (r[into_gum], c[into_gum])), shape=(len(nodes), len(nodes))
            )
            d = dijkstra(
                adj, directed=True, indices=np.arange(len(seeds)), min_only=True, limit=limit
            )
            dc = d[len(seeds) :]
            ok = np.isfinite(dc)
            band_idx = np.concatenate([band_idx, cand[ok]])
            dist_band = np.concatenate([dist_band, dc[ok]])
        if len(band_idx) == 0:
            continue
        in_band[band_idx] = True
        # source: core faces next to the band; sink: band faces next to outside M_i'
        nbb = g.nbr[band_idx]
        okb = nbb >= 0
        nbb0 = np.where(okb, nbb, 0)
        is_core = (pre[nbb0] == tooth) & ~in_band[nbb0]
        # the scan's open border is never tooth: band faces on it are sinks too,
        # otherwise a band that reaches the border lets the cut escape for free
        snk_l = (okb & ~in_band[nbb0] & ~is_core).any(axis=1) | (~okb).any(axis=1)
        src = np.unique(nbb0[okb & is_core])
        nodes = np.concatenate([band_idx, src])
        local[nodes] = np.arange(len(nodes))
        r, c, arc = _local_arcs(nodes, local, g)
        local[nodes] = -1
        in_band[band_idx] = False
        nb_ = len(band_idx)
        und = (r < c) & (r < nb_)  # one direction per arc, at least one end in the band
        r, c, arc = r[und], c[und], arc[und]
        if len(arc) == 0:
            continue
        if not snk_l.any():
            side = np.ones(len(nodes), bool)
        else:
            cap = _arc_capacities(capacity, cs, l2, ad, arc)
            side = _min_cut_source_side(
                len(nodes), r, c, cap, np.arange(nb_, len(nodes)), np.flatnonzero(snk_l)
            )
        won = side[:nb_]
        lost = band_idx[~won & (pre[band_idx] == tooth)]
        tooth_of[lost] = 0
        gained = won & (pre[band_idx] == 0)
        gf = band_idx[gained]
        gd = dist_band[gained]
        take = gd < best[gf]
        claim[gf[take]] = tooth
        best[gf[take]] = gd[take]
    res = tooth_of.copy()
    res[claim > 0] = claim[claim > 0]
    res = _drop_face_fragments(res, out, g)
    if smooth:
        res = _fill_spikes(res, g.nbr)
    return res.astype(np.int32)


def merge_fragments(
    vertices: np.ndarray,
    faces: np.ndarray,
    face_instances: np.ndarray,
    fraction: float = 0.2,
    max_teeth: int = 16,
    graph: DualGraph | None = None,
) -> np.ndarray:
    """Merge tooth fragments into their neighbour, and keep at most ``max_teeth`` teeth.

    An instance whose surface area is below ``fraction`` × the median tooth area is
    a fragment (an over-split molar, a sliver the mask left behind): it joins the
    tooth it shares the most mesh edges with, or becomes gum when it touches no
    tooth.  If more than ``max_teeth`` instances remain (one jaw has at most 16
    teeth), the smallest become gum.  Numbering needs this: a side can hold at
    most 8 teeth.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    face_instances : (m,) int
        0 = gum, positive ids for teeth.
    fraction : float
    max_teeth : int
    graph : DualGraph, optional
        Precomputed :func:`dual_graph` of the mesh.

    Returns
    -------
    (m,) int32
        Same ids (a merged fragment takes its neighbour's id).
    """
    v, f = check_mesh_arrays(vertices, faces)
    lab = np.asarray(face_instances).astype(np.int64).copy()
    if lab.shape != (len(f),):
        raise ValueError(f"face_instances must have shape ({len(f)},), got {lab.shape}")
    area = face_areas(v, f)
    g = dual_graph(v, f) if graph is None else graph
    for _ in range(4):  # a fragment may merge into another fragment first
        ids = np.unique(lab[lab > 0])
        if ids.size == 0:
            break
        size = np.bincount(lab, weights=area, minlength=int(ids.max()) + 1)
        small = ids[size[ids] < fraction * float(np.median(size[ids]))]
        if small.size == 0:
            break
        la, lb = lab[g.fa], lab[g.fb]
        cross = (la != lb) & (la > 0) & (lb > 0)
        a = np.concatenate([la[cross], lb[cross]])
        b = np.concatenate([lb[cross], la[cross]])
        changed = False
        for s in small.tolist():
            nb = b[a == s]
            nb = nb[~np.isin(nb, small)] if np.any(~np.isin(nb, small)) else nb
            lab[lab == s] = int(np.bincount(nb).argmax()) if nb.size else 0
            changed = True
        if not changed:
            break
    ids = np.unique(lab[lab > 0])
    if ids.size > max_teeth:
        size = np.bincount(lab, weights=area, minlength=int(ids.max()) + 1)
        drop = ids[np.argsort(size[ids])[: ids.size - max_teeth]]
        lab[np.isin(lab, drop)] = 0
    return lab.astype(np.int32)
