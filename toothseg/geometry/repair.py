"""Topological repair into a disk.

* :func:`repair_topology` turns the loaded mesh into a working copy that is a
  topological disk (one component, edge- and vertex-manifold, one boundary
  loop, Euler characteristic 1), recording every change as a
  :class:`~toothseg.types.RepairStep`.  The input :class:`Mesh` is untouched.

The plausibility checks are :mod:`toothseg.geometry.validate`; moving labels of the working
copy back to the input is :func:`toothseg.geometry.labels.propagate_labels`.

Everything is vectorised over faces / edges (numpy, scipy.sparse); the only
Python loops run over handles and over the vertices of a cut cycle.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order, connected_components

from toothseg.errors import InvalidMeshError, NotAJawError
from toothseg.geometry.topology import (
    EdgeTopology,
    corner_major,
    edge_topology,
    face_areas,
    half_edge_ends,
)
from toothseg.io.mesh_io import row_hash
from toothseg.types import Mesh, RepairStep, WorkMesh

__all__ = [
    "RepairEdges",
    "repair_edges",
    "repair_topology",
    "topology_summary",
]

_MAX_HANDLE_ROUNDS = 60


# =========================================================================== helpers


@dataclass(frozen=True)
class RepairEdges:
    """The edge topology of one input mesh, shared by :func:`validate_scan` and
    :func:`repair_topology` (see :func:`repair_edges`).

    Attributes
    ----------
    topology : EdgeTopology
        :func:`~toothseg.geometry.topology.edge_topology` of ``faces``.
    faces : (m, 3) int64
        The faces it was computed from.
    n_vertices : int
    """

    topology: EdgeTopology
    faces: np.ndarray
    n_vertices: int

    def matches(self, faces: np.ndarray, n_vertices: int) -> bool:
        """Whether these are the edges of ``faces`` over ``n_vertices`` vertices."""
        return self.n_vertices == int(n_vertices) and np.array_equal(self.faces, faces)


def _half_edge_faces(n_faces: int) -> np.ndarray:
    """(3m,) int64 face of every half-edge ``3 t + c``."""
    return np.repeat(np.arange(n_faces, dtype=np.int64), 3)


def _n_components(n: int, a: np.ndarray, b: np.ndarray) -> tuple[int, np.ndarray]:
    g = sp.coo_matrix((np.ones(a.size, np.int8), (a, b)), shape=(n, n)).tocsr()
    n_comp, labels = connected_components(g, directed=False)
    return int(n_comp), labels


def _boundary_loops(faces: np.ndarray, edges: EdgeTopology) -> tuple[np.ndarray, np.ndarray, int]:
    """Boundary half-edges and the loop id of each.

    Returns
    -------
    he : (b,) int64
        Boundary half-edge indices.
    loop : (b,) int64
        Loop id of each boundary half-edge, ``0 .. n_loops - 1``.
    n_loops : int
    """
    he = edges.boundary_half_edges()
    if he.size == 0:
        return he, np.zeros(0, np.int64), 0
    tails, heads = half_edge_ends(faces)
    u, v = tails[he], heads[he]
    verts, inv = np.unique(np.concatenate([u, v]), return_inverse=True)
    k = he.size
    n_loops, lab = _n_components(verts.size, inv[:k], inv[k:])
    return he, lab[inv[:k]].astype(np.int64), int(n_loops)


def topology_summary(vertices: np.ndarray, faces: np.ndarray) -> dict[str, int]:
    """Counts that decide whether a triangle mesh is a topological disk.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64

    Returns
    -------
    dict
        ``components`` (edge-connected, over referenced vertices),
        ``non_manifold_edges`` (edges with > 2 faces or two faces of the same
        orientation), ``non_manifold_vertices`` (vertices with more than one
        fan of faces), ``boundary_loops``, ``euler`` (V - E + F over referenced
        vertices), ``unreferenced_vertices``.  A disk has 1, 0, 0, 1, 1.
    """
    n = int(vertices.shape[0])
    faces = np.asarray(faces, np.int64)
    e = edge_topology(faces, n)
    used = np.unique(faces)
    a, b, _ = e.half_edge_pairs
    tails = faces.ravel()
    flipped = int((tails[a] == tails[b]).sum())
    n_comp, _ = _n_components(faces.shape[0], a // 3, b // 3)
    nm_vertices = int(_bowtie_vertices(faces, _fan_labels(faces, e), n).sum())
    _, _, n_loops = _boundary_loops(faces, e)
    return {
        "components": int(n_comp),
        "non_manifold_edges": int((e.count > 2).sum()) + flipped,
        "non_manifold_vertices": nm_vertices,
        "boundary_loops": n_loops,
        "euler": int(used.size - len(e.count) + faces.shape[0]),
        "unreferenced_vertices": int(n - used.size),
    }


def _fan_labels(faces: np.ndarray, e: EdgeTopology) -> np.ndarray:
    """Fan id of every corner (corner index ``3 f + k``), for vertex manifoldness.

    Two corners at the same vertex are in one fan when their faces share an
    edge through that vertex (an edge with exactly two oppositely oriented
    faces).  Corner ``3 f + k`` is also the half-edge leaving the vertex in
    face ``f``; rotating around the vertex maps it to the twin of the half-edge
    entering the vertex in ``f``.  Fans are the orbits of this rotation (cycles
    for interior fans, chains ending at a boundary for the others), found as
    connected components of the graph ``corner -> rotated corner`` (at most one
    out-edge per corner, so its CSR form is built without sorting).
    """
    m = faces.shape[0]
    if m == 0:
        return np.zeros(0, np.int64)
    # the half-edge entering the corner's vertex in the same face: 3 f + (k + 2) % 3
    prev = (3 * np.arange(m, dtype=np.int64)[:, None] + np.array([2, 0, 1])).ravel()
    nxt = e.twins(faces)[prev]
    has = nxt >= 0
    indptr = np.zeros(3 * m + 1, np.int64)
    np.cumsum(has, out=indptr[1:])
    g = sp.csr_matrix((np.ones(int(indptr[-1]), np.int8), nxt[has], indptr), shape=(3 * m, 3 * m))
    _, lab = connected_components(g, directed=True, connection="weak")
    result: np.ndarray = lab.astype(np.int64)
    return result


def _bowtie_vertices(faces: np.ndarray, fans: np.ndarray, n_vertices: int) -> np.ndarray:
    """(n,) bool: vertices whose corners lie in more than one fan."""
    corner_v = faces.ravel()
    some = np.full(n_vertices, -1, np.int64)
    some[corner_v] = fans
    bad = np.zeros(n_vertices, bool)
    bad[corner_v[fans != some[corner_v]]] = True
    return bad


class _Acc:
    """Accumulates repair counts per action, in first-seen order."""

    def __init__(self) -> None:
        self.counts: dict[str, int] = {}
        self.details: dict[str, str] = {}

    def add(self, action: str, count: int, detail: str) -> None:
        if count <= 0:
            return
        self.counts[action] = self.counts.get(action, 0) + int(count)
        self.details[action] = detail

    def steps(self) -> list[RepairStep]:
        return [RepairStep(a, c, self.details[a]) for a, c in self.counts.items()]


def repair_edges(mesh: Mesh) -> RepairEdges:
    """Edge topology of ``mesh`` (one sort of its half-edges), to share between
    :func:`validate_scan` and :func:`repair_topology`.

    Parameters
    ----------
    mesh : Mesh

    Returns
    -------
    RepairEdges
        Opaque; pass it as ``edges=`` to both functions for the same, unchanged mesh.
    """
    faces = np.asarray(mesh.faces, np.int64)
    return RepairEdges(edge_topology(faces, mesh.n_vertices), faces, int(mesh.n_vertices))


def _given_edges(
    edges: RepairEdges | None, faces: np.ndarray, n_vertices: int
) -> EdgeTopology | None:
    """The topology in ``edges`` after checking it belongs to ``faces`` (None when not given)."""
    if edges is None:
        return None
    if not isinstance(edges, RepairEdges) or not edges.matches(faces, n_vertices):
        raise InvalidMeshError("edges= was computed for a different mesh; use repair_edges(mesh)")
    return edges.topology


# =========================================================================== repair


def _duplicate_vertex_representatives(v: np.ndarray) -> np.ndarray:
    """(n,) int64 lowest index of the vertex at exactly the same position."""
    n = v.shape[0]
    c = np.ascontiguousarray(v, np.float64) + 0.0  # -0.0 == 0.0
    h = row_hash(c)
    hs = np.sort(h)
    rep = np.arange(n, dtype=np.int64)
    dup_h = hs[1:][hs[1:] == hs[:-1]]
    if dup_h.size == 0:
        return rep
    cand = np.flatnonzero(np.isin(h, dup_h))
    rows = c[cand].view(np.dtype((np.void, 24))).ravel()
    _, first, inv = np.unique(rows, return_index=True, return_inverse=True)
    rep[cand] = cand[first[inv.ravel()]]
    return rep


class _State:
    """Mutable working copy during repair."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        self.V = vertices  # original vertices, then added ones
        self.src = np.arange(vertices.shape[0], dtype=np.int64)  # original index or -1
        self.F = faces
        self.fmap = np.arange(faces.shape[0], dtype=np.int64)
        self._area: np.ndarray | None = None

    @property
    def area(self) -> np.ndarray:
        """(m,) float64 face areas, computed when first needed."""
        if self._area is None:
            self._area = face_areas(self.V, self.F)
        return self._area

    def keep(self, mask: np.ndarray) -> int:
        dropped = int(mask.size - mask.sum())
        if dropped:
            self.F = self.F[mask]
            self.fmap = self.fmap[mask]
            if self._area is not None:
                self._area = self._area[mask]
        return dropped

    @property
    def n(self) -> int:
        return int(self.V.shape[0])


def _drop_nonmanifold_edges(st: _State, e: EdgeTopology, acc: _Acc) -> EdgeTopology | None:
    """Edges with > 2 faces keep their two largest faces; flipped pairs lose the smaller.

    Returns the edges of the remaining faces, or ``None`` when nothing changed.
    """
    m = st.F.shape[0]
    multi = e.count > 2
    a, b, _ = e.half_edge_pairs
    tails = st.F.ravel()
    flipped = tails[a] == tails[b]
    if not multi.any() and not flipped.any():
        return None
    drop = np.zeros(m, bool)
    if multi.any():
        # half-edges of the offending edges only, grouped by edge, corner-major in a group
        he, g = e.grouped_half_edges(multi)
        # rank the faces of each offending edge by area, largest first
        o = np.lexsort((-st.area[he // 3], g))
        he, g = he[o], g[o]
        starts = np.flatnonzero(np.r_[True, g[1:] != g[:-1]])
        rank = np.arange(he.size) - np.repeat(starts, np.diff(np.r_[starts, he.size]))
        drop[he[rank >= 2] // 3] = True
    n_multi = int(drop.sum())
    if flipped.any():
        fa, fb = a[flipped] // 3, b[flipped] // 3
        smaller = np.where(st.area[fa] <= st.area[fb], fa, fb)
        drop[smaller] = True
    n_flip = int(drop.sum()) - n_multi
    acc.add(
        "remove_non_manifold_edge_faces",
        n_multi,
        "faces beyond the two largest at edges shared by more than two faces",
    )
    acc.add(
        "remove_flipped_faces",
        n_flip,
        "smaller face of edges whose two faces have opposite orientation",
    )
    return _keep(st, e, ~drop)


def _drop_nonmanifold_vertices(st: _State, e: EdgeTopology, acc: _Acc) -> EdgeTopology | None:
    """At vertices with several fans keep the fan of largest area, drop the others.

    Returns the edges of the remaining faces, or ``None`` when nothing changed.
    """
    m = st.F.shape[0]
    fans = _fan_labels(st.F, e)
    corner_v = st.F.ravel()
    bad_v = _bowtie_vertices(st.F, fans, st.n)
    if not bad_v.any():
        return None
    sel = np.flatnonzero(bad_v[corner_v])
    sel = sel[
        np.argsort(corner_major(sel, m))
    ]  # corner-major: fan areas summed, ties broken as before
    cv, cf, cl = corner_v[sel], sel // 3, fans[sel]
    fan_area = np.bincount(fans[sel], weights=st.area[cf], minlength=3 * m)
    o = np.lexsort((-fan_area[cl], cv))
    cv, cf, cl = cv[o], cf[o], cl[o]
    first = np.r_[True, cv[1:] != cv[:-1]]
    best = np.repeat(cl[first], np.diff(np.r_[np.flatnonzero(first), cv.size]))
    drop = np.zeros(m, bool)
    drop[cf[cl != best]] = True
    acc.add(
        "remove_non_manifold_vertex_faces",
        int(drop.sum()),
        f"smaller fans at {int(bad_v.sum())} bow-tie vertices",
    )
    return _keep(st, e, ~drop)


def _keep_largest_component(st: _State, e: EdgeTopology, acc: _Acc) -> EdgeTopology | None:
    """Keep the largest edge-connected component (by area); ``None`` when already connected."""
    m = st.F.shape[0]
    a, b, _ = e.half_edge_pairs
    n_comp, lab = _n_components(m, a // 3, b // 3)
    if n_comp <= 1:
        return None
    comp_area = np.bincount(lab, weights=st.area, minlength=n_comp)
    best = int(np.argmax(comp_area))
    keep = lab == best
    acc.add(
        "remove_small_components",
        n_comp - 1,
        f"kept the largest of {n_comp} components by area, dropped {int(m - keep.sum())} faces",
    )
    return _keep(st, e, keep)


def _keep(st: _State, e: EdgeTopology, keep: np.ndarray) -> EdgeTopology:
    """Keep the faces ``keep`` (bool mask) and return their edges (no new sort)."""
    st.keep(keep)
    return e.subset(keep)


def _clean(st: _State, acc: _Acc, e: EdgeTopology | None = None) -> EdgeTopology:
    """Make the face list edge- and vertex-manifold and connected; return its edges.

    ``e``, when given, must be the edges of the current ``st.F``.
    """
    for _ in range(50):
        if st.F.shape[0] == 0:
            raise NotAJawError("no usable surface left after removing non-manifold parts")
        if e is None:
            e = edge_topology(st.F, st.n)
        e = _drop_nonmanifold_edges(st, e, acc) or e
        if st.F.shape[0] == 0:
            raise NotAJawError("no usable surface left after removing non-manifold parts")
        e2 = _drop_nonmanifold_vertices(st, e, acc)
        changed = e2 is not None
        e = e2 or e
        if st.F.shape[0] == 0:
            raise NotAJawError("no usable surface left after removing non-manifold parts")
        e3 = _keep_largest_component(st, e, acc)
        changed = changed or e3 is not None
        e = e3 or e
        if not changed:
            return e
    raise NotAJawError("could not make the surface manifold")  # pragma: no cover


def _fill_holes(st: _State, e: EdgeTopology, acc: _Acc) -> int:
    """Fill every boundary loop except the longest with a centroid fan.

    Returns the number of boundary loops before filling (0: closed surface).
    """
    he, loop, n_loops = _boundary_loops(st.F, e)
    if n_loops <= 1:
        return n_loops
    tails, heads = half_edge_ends(st.F)
    u, v = tails[he], heads[he]
    length = np.bincount(loop, weights=np.linalg.norm(st.V[u] - st.V[v], axis=1), minlength=n_loops)
    outer = int(np.argmax(length))
    fill = loop != outer
    u, v, lp = u[fill], v[fill], loop[fill]
    ids, lp = np.unique(lp, return_inverse=True)
    cnt = np.bincount(lp)
    centroid = (
        np.stack([np.bincount(lp, weights=st.V[u, k]) for k in range(3)], axis=1) / cnt[:, None]
    )
    base = st.n
    st.V = np.vstack([st.V, centroid])
    st.src = np.concatenate([st.src, np.full(ids.size, -1, np.int64)])
    new_f = np.stack([v, u, base + lp], axis=1)
    st.F = np.vstack([st.F, new_f])
    st.fmap = np.concatenate([st.fmap, np.full(new_f.shape[0], -1, np.int64)])
    if st._area is not None:
        st._area = np.concatenate([st._area, face_areas(st.V, new_f)])
    acc.add(
        "fill_holes",
        int(ids.size),
        "boundary loops other than the longest closed with a centroid fan (new faces "
        "and vertices map to -1)",
    )
    return n_loops


def _genus(st: _State, e: EdgeTopology) -> int:
    """Genus of the cleaned, connected surface with one boundary loop."""
    used = int(np.count_nonzero(np.bincount(st.F.ravel(), minlength=st.n)))
    chi = used - len(e.count) + int(st.F.shape[0])
    return (1 - chi) // 2


def _tree_path(pred: np.ndarray, a: int, b: int) -> list[int]:
    """Vertices of the tree path a -> lca -> b (python loop over the path length only)."""
    up = [a]
    while pred[a] >= 0:
        a = int(pred[a])
        up.append(a)
    on_up = {x: i for i, x in enumerate(up)}
    right = [b]
    while b not in on_up:
        b = int(pred[b])
        right.append(b)
    return up[: on_up[b] + 1] + right[-2::-1]


def _cut_handles(st: _State, e: EdgeTopology, genus: int, acc: _Acc) -> EdgeTopology:
    """Remove a strip of faces along short non-separating cycles (tree-cotree).

    The primal tree is a BFS tree of the vertex graph; the cotree spans the
    faces plus one virtual face capping the boundary, through edges not in the
    primal tree.  Each edge in neither tree closes a non-separating cycle; the
    shortest, mutually far-apart ones are cut.
    """
    n, m = st.n, st.F.shape[0]
    # each edge's first half-edge (corner-major, as before issue 11: the BFS root and the
    # cycles' direction follow it) and, for two-face edges, the second
    tails, heads = half_edge_ends(st.F)
    first = e.he_order[e.start]
    a, b, two_edges = e.half_edge_pairs
    first[two_edges] = a
    eu = tails[first]
    ev = heads[first]
    g = sp.coo_matrix((np.ones(eu.size, np.int8), (eu, ev)), shape=(n, n)).tocsr()
    root = int(eu[0])
    _, pred = breadth_first_order(g, root, directed=False, return_predecessors=True)
    # edges of the primal tree: one endpoint is the BFS parent of the other
    in_tree = (pred[eu] == ev) | (pred[ev] == eu)
    # dual graph: faces 0..m-1 plus virtual face m for the boundary
    f1 = first // 3
    f2 = np.full(len(e.count), m, np.int64)
    two = e.count == 2
    f2[two_edges] = b // 3
    cand = ~in_tree
    dg = sp.coo_matrix(
        (np.ones(int(cand.sum()), np.int8), (f1[cand], f2[cand])), shape=(m + 1, m + 1)
    ).tocsr()
    _, dpred = breadth_first_order(dg, m, directed=False, return_predecessors=True)
    # cotree membership by face pair (a face with two boundary edges has both
    # of them in the cotree when its link to the virtual face is)
    in_cotree = cand & ((dpred[f1] == f2) | (dpred[f2] == f1))
    gens = np.flatnonzero(cand & ~in_cotree & two)
    if gens.size == 0:
        raise NotAJawError("could not locate the handles of the surface")
    cycles = [_tree_path(pred, int(eu[i]), int(ev[i])) for i in gens]
    order = np.argsort([len(c) for c in cycles], kind="stable")
    # vertex -> faces incidence to collect strips
    corner_v, corner_f = tails, _half_edge_faces(m)
    inc = sp.csr_matrix((np.ones(corner_v.size, np.int8), (corner_v, corner_f)), shape=(n, m))
    blocked = np.zeros(n, bool)
    drop = np.zeros(m, bool)
    cut = 0
    for i in order:
        cyc = np.asarray(cycles[i], np.int64)
        if blocked[cyc].any():
            continue
        faces_i = inc[cyc].indices
        drop[faces_i] = True
        # keep later cycles away from this strip's two-ring
        ring = np.unique(st.F[faces_i])
        ring2 = np.unique(st.F[inc[ring].indices])
        blocked[ring2] = True
        cut += 1
        if cut >= genus:
            break
    acc.add(
        "cut_handles",
        cut,
        "strips of faces along short non-separating cycles removed (then capped)",
    )
    return _keep(st, e, ~drop)


def repair_topology(mesh: Mesh, edges: RepairEdges | None = None) -> WorkMesh:
    """Repair a copy of ``mesh`` into a topological disk.

    Steps, each recorded in ``WorkMesh.repairs`` only when it changed something:
    merge exactly-duplicate vertices, remove degenerate and duplicate faces,
    remove faces at non-manifold edges and bow-tie vertices, keep the largest
    connected component (by area), cut handles along short non-separating
    cycles, and fill every boundary loop except the longest (the outer boundary)
    with a fan around a new centroid vertex.

    Parameters
    ----------
    mesh : Mesh
    edges : RepairEdges, optional
        :func:`repair_edges` of ``mesh``, to reuse (e.g. from :func:`validate_scan`);
        used as is when no vertex is merged and no face is dropped before cleaning.

    Returns
    -------
    WorkMesh
        One component, edge- and vertex-manifold, exactly one boundary loop,
        Euler characteristic 1.  ``vertex_map`` / ``face_map`` give original
        indices, ``-1`` for vertices / faces added by hole filling;
        ``trimmed_vertices`` is empty.

    Raises
    ------
    NotAJawError
        The surface is closed or nothing disk-like is left.
    InvalidMeshError
        The mesh has no faces.
    """
    v0 = np.asarray(mesh.vertices, np.float64)
    f0 = np.asarray(mesh.faces, np.int64)
    if f0.shape[0] == 0:
        raise InvalidMeshError("mesh has no faces")
    acc = _Acc()
    n0 = v0.shape[0]

    # merge exactly-equal positions (working copy only); representative = lowest index
    rep = _duplicate_vertex_representatives(v0)
    n_merged = int((rep != np.arange(n0)).sum())
    f = rep[f0] if n_merged else f0
    acc.add("merge_duplicate_vertices", n_merged, "vertices at exactly the same position merged")
    st = _State(v0, f)

    degenerate = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    acc.add("remove_degenerate_faces", st.keep(~degenerate), "faces with a repeated vertex")
    srt = np.sort(st.F, axis=1)
    if float(n0) ** 3 < 2.0**62:
        fkey = (srt[:, 0] * np.int64(n0) + srt[:, 1]) * np.int64(n0) + srt[:, 2]
    else:  # pragma: no cover - > 2M vertices
        fkey = np.unique(srt, axis=0, return_inverse=True)[1].ravel()
    sk = np.sort(fkey)
    if (sk[1:] == sk[:-1]).any():
        _, firstf = np.unique(fkey, return_index=True)
        keep = np.zeros(st.F.shape[0], bool)
        keep[firstf] = True
        acc.add(
            "remove_duplicate_faces",
            st.keep(keep),
            "faces with the same three vertices as an earlier face",
        )

    given = _given_edges(edges, f0, n0)
    e = _clean(st, acc, given if given is not None and st.F is f0 else None)
    for _ in range(_MAX_HANDLE_ROUNDS):
        n_loops = _fill_holes(st, e, acc)
        if n_loops == 0:
            raise NotAJawError("closed surface without boundary, expected an open scan of one jaw")
        if n_loops > 1:
            e = edge_topology(st.F, st.n)
        genus = _genus(st, e)
        if genus <= 0:
            if genus < 0:  # pragma: no cover - impossible for a connected manifold
                raise NotAJawError("could not repair the surface into a disk")
            break
        e = _clean(st, acc, _cut_handles(st, e, genus, acc))
    else:
        raise NotAJawError("could not cut the handles of the surface")

    # compact: referenced vertices only, in original order (added ones last)
    used = np.flatnonzero(np.bincount(st.F.ravel(), minlength=st.n))
    remap = np.full(st.n, -1, np.int64)
    remap[used] = np.arange(used.size)
    faces = remap[st.F]
    vertex_map = st.src[used]
    unref = n0 - int((vertex_map >= 0).sum()) - n_merged
    acc.add(
        "drop_unreferenced_vertices",
        unref,
        "original vertices not in the working surface (labelled by nearest neighbour)",
    )
    work = WorkMesh(
        vertices=st.V[used],
        faces=faces,
        vertex_map=vertex_map,
        face_map=st.fmap.copy(),
        repairs=acc.steps(),
    )
    return work
