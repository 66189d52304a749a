"""Mesh topology and the per-face primitives, computed once: edges, half-edges, face
adjacency (the dual graph), boundary, face areas and normals.

Every module that needs edges or areas takes them from here (before issue 11 they were
written out in eight places, with two half-edge numberings).  One numbering is used:
half-edge ``3 t + c`` runs from ``faces[t, c]`` to ``faces[t, (c + 1) % 3]``.

:class:`MeshTopology` bundles them with cached properties::

    topo = MeshTopology(vertices, faces)
    topo.edges, topo.edge_faces, topo.boundary_vertices, topo.face_areas, topo.dual_graph

The functions (:func:`edge_topology`, :func:`face_areas`, :func:`face_normals`,
:func:`mesh_edges`, :func:`dual_graph`) are the same computations for callers that need
one of them.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from toothseg.types import check_mesh_arrays

__all__ = [
    "DualGraph",
    "EdgeTopology",
    "MeshTopology",
    "corner_major",
    "dual_graph",
    "edge_topology",
    "face_areas",
    "face_edge_keys",
    "face_normals",
    "half_edge_ends",
    "half_edges",
    "mesh_edges",
    "vertex_normal_sums",
    "vertex_normals",
]


@dataclass
class EdgeTopology:
    """Undirected edges of a triangle mesh and the half-edge -> edge map.

    Built by :func:`edge_topology`; ``edges`` and ``he_edge`` are computed on first use.

    Attributes
    ----------
    keys : (k,) int64
        Key ``i * n + j`` of each unique edge ``(i, j)``, ``i < j``, ascending.
    n_vertices : int
    count : (k,) int64
        Number of faces using each edge (1 = boundary, 2 = interior).
    he_order : (3m,) int64
        Half-edges sorted by edge: those of edge ``e`` are
        ``he_order[start[e] : start[e] + count[e]]`` with ``start = cumsum(count) - count``.
    edges : (k, 2) int64
        Unique undirected edges, smaller vertex first, sorted by ``(i, j)``.
    he_edge : (3m,) int64
        Edge of each half-edge, face-major order ``(0,1), (1,2), (2,0)``
        (half-edge ``3 t + c`` runs from ``faces[t, c]`` to ``faces[t, (c+1) % 3]``).
    """

    keys: np.ndarray
    n_vertices: int
    count: np.ndarray
    he_order: np.ndarray

    @cached_property
    def edges(self) -> np.ndarray:
        """(k, 2) int64: unique undirected edges, smaller vertex first, rows sorted."""
        i, j = np.divmod(self.keys, np.int64(self.n_vertices))
        return np.stack([i, j], axis=1)

    @cached_property
    def he_edge(self) -> np.ndarray:
        """(3m,) int64: the edge of each half-edge ``3 t + c``."""
        he_edge = np.empty(len(self.he_order), dtype=np.int64)
        he_edge[self.he_order] = np.repeat(np.arange(len(self.count), dtype=np.int64), self.count)
        return he_edge

    @cached_property
    def start(self) -> np.ndarray:
        """(k,) int64: where each edge's half-edges begin in :attr:`he_order`."""
        start: np.ndarray = np.cumsum(self.count) - self.count
        return start

    def face_pairs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Faces across each two-face edge: ``(fa, fb, edge)``, all (k2,) int64."""
        start = self.start
        e2 = np.flatnonzero(self.count == 2)
        s0 = start[e2]
        return self.he_order[s0] // 3, self.he_order[s0 + 1] // 3, e2

    @cached_property
    def half_edge_pairs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The two half-edges of each two-face edge, in corner-major order.

        Returns
        -------
        a, b : (k2,) int64
            Half-edges (``3 t + c``) of edge ``edge[i]``; ``a`` is the one that comes first in
            corner-major order ``c * m + t`` (the order the repair tables used before issue
            11, kept so that ties between the two faces break as they did).
        edge : (k2,) int64
            The two-face edges, ascending.
        """
        e2 = np.flatnonzero(self.count == 2)
        s0 = self.start[e2]
        a, b = self.he_order[s0], self.he_order[s0 + 1]
        # a < b (he_order is sorted by half-edge within an edge), so b comes first in
        # corner-major order exactly when its corner is smaller
        swap = b % 3 < a % 3
        return np.where(swap, b, a), np.where(swap, a, b), e2

    def boundary_half_edges(self) -> np.ndarray:
        """(b,) int64: the half-edge of each one-face (border) edge, in edge order."""
        border: np.ndarray = self.he_order[self.start[self.count == 1]]
        return border

    def grouped_half_edges(self, edge_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The half-edges of the edges ``edge_mask``, grouped by edge, corner-major in a group.

        Parameters
        ----------
        edge_mask : (k,) bool

        Returns
        -------
        he : (h,) int64
            Half-edges ``3 t + c``; within an edge ordered by ``c * m + t``.
        group : (h,) int64
            ``0 .. s - 1``: which of the ``s`` selected edges (ascending) each belongs to.
        """
        sel = np.flatnonzero(edge_mask)
        cnt = self.count[sel]
        group = np.repeat(np.arange(sel.size, dtype=np.int64), cnt)
        offs = np.arange(group.size, dtype=np.int64) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        he = self.he_order[self.start[sel][group] + offs]
        o = np.lexsort((corner_major(he, len(self.he_edge) // 3), group))
        return he[o], group[o]

    def twins(self, faces: np.ndarray) -> np.ndarray:
        """Opposite half-edge across each consistently oriented two-face edge.

        Parameters
        ----------
        faces : (m, 3) int64
            The faces these edges were computed from.

        Returns
        -------
        (3m,) int64
            The twin of half-edge ``3 t + c``, ``-1`` on border, non-manifold and flipped
            edges (whose two half-edges run the same way).
        """
        corners = np.asarray(faces, np.int64).ravel()  # the tail of half-edge 3 t + c
        a, b, _ = self.half_edge_pairs
        ok = corners[a] == corners[b - b % 3 + (b + 1) % 3]  # tail of a is the head of b
        twin = np.full(corners.size, -1, np.int64)
        twin[a[ok]] = b[ok]
        twin[b[ok]] = a[ok]
        return twin

    def subset(self, keep: np.ndarray) -> EdgeTopology:
        """The edge topology of ``faces[keep]`` without sorting again.

        Dropping faces keeps the relative order of the remaining half-edges (by edge key, then
        half-edge index, both renumbered monotonically), so the sorted arrays are filtered.

        Parameters
        ----------
        keep : (m,) bool
            Faces kept.

        Returns
        -------
        EdgeTopology
            Equal to ``edge_topology(faces[keep], n_vertices)``.
        """
        keep = np.asarray(keep, dtype=bool)
        kept = np.repeat(keep, 3)  # per half-edge
        new_index = np.cumsum(kept) - 1  # of each kept half-edge, 3 t' + c
        sel = kept[self.he_order]
        order = new_index[self.he_order[sel]]
        # half-edges kept per edge, summed over each edge's run of he_order (sequential)
        count = (
            np.add.reduceat(sel, self.start, dtype=np.int64)
            if len(self.count)
            else np.zeros(0, np.int64)
        )
        alive = count > 0
        return EdgeTopology(self.keys[alive], self.n_vertices, count[alive], order)

    def boundary_vertices(self, n_vertices: int) -> np.ndarray:
        """(n,) bool: vertex on an edge used by exactly one face."""
        be = self.edges[self.count == 1]
        mask = np.zeros(n_vertices, dtype=bool)
        mask[be.ravel()] = True
        return mask


def edge_topology(faces: np.ndarray, n_vertices: int) -> EdgeTopology:
    """Edges, half-edge map and edge use counts with one argsort of the edge keys.

    Parameters
    ----------
    faces : (m, 3) int64
    n_vertices : int

    Returns
    -------
    EdgeTopology
    """
    f = np.asarray(faces, dtype=np.int64)
    n = np.int64(n_vertices)
    a = f.ravel()
    b = f[:, [1, 2, 0]].ravel()
    key = np.minimum(a, b) * n + np.maximum(a, b)
    sh = max(int(len(key) - 1).bit_length(), 1)
    if len(key) and int(n) * int(n) < (1 << (62 - sh)):
        # sort (key, half-edge) packed in one int64: about 2x faster than argsort
        packed = (key << sh) | np.arange(len(key), dtype=np.int64)
        packed.sort()
        order = packed & ((1 << sh) - 1)
        ks = packed >> sh
    else:
        order = np.argsort(key, kind="stable")
        ks = key[order]
    new = np.empty(len(ks), dtype=bool)
    if len(ks):
        new[0] = True
        np.not_equal(ks[1:], ks[:-1], out=new[1:])
    count = np.diff(np.append(np.flatnonzero(new), len(ks)))
    return EdgeTopology(ks[new], int(n_vertices), count, order)


def half_edge_ends(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start and end vertex of every half-edge ``3 t + c`` (``faces[t, c] -> faces[t, (c+1) % 3]``).

    Parameters
    ----------
    faces : (m, 3) int64

    Returns
    -------
    tails, heads : (3m,) int64
    """
    f = np.asarray(faces, np.int64)
    return f.ravel(), f[:, [1, 2, 0]].ravel()


def corner_major(half_edge: np.ndarray, n_faces: int) -> np.ndarray:
    """Corner-major index ``c * m + t`` of half-edges ``3 t + c``: the order in which ties
    between the faces of an edge break (as in the per-module tables before issue 11).

    Parameters
    ----------
    half_edge : (h,) int64
    n_faces : int
        ``m``.

    Returns
    -------
    (h,) int64
    """
    he = np.asarray(half_edge, np.int64)
    index: np.ndarray = (he % 3) * np.int64(n_faces) + he // 3
    return index


def face_edge_keys(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Undirected key ``min * n + max`` of each face's three edges, for counting or matching
    edges of a subset of faces without the whole mesh's topology.

    Parameters
    ----------
    faces : (m, 3) int64
    n_vertices : int
        Larger than every index.

    Returns
    -------
    (m, 3) int64
        Key of edge ``(faces[t, c], faces[t, (c + 1) % 3])`` at ``[t, c]``.
    """
    f = np.asarray(faces, np.int64)
    nxt = f[:, [1, 2, 0]]
    keys: np.ndarray = np.minimum(f, nxt) * np.int64(n_vertices) + np.maximum(f, nxt)
    return keys


def half_edges(faces: np.ndarray) -> np.ndarray:
    """Directed half-edges ``(tail, head)``, row ``3 t + c`` for corner ``c`` of face ``t``.

    Parameters
    ----------
    faces : (m, 3) int64

    Returns
    -------
    (3m, 2) int64
    """
    tails, heads = half_edge_ends(faces)
    return np.stack([tails, heads], axis=1)


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Triangle areas.

    Parameters
    ----------
    vertices : (n, 3) float64
        Millimetres.
    faces : (m, 3) int64

    Returns
    -------
    (m,) float64
        mm², 0 for a degenerate face.
    """
    tri = np.asarray(vertices, np.float64)[np.asarray(faces, np.int64)]
    area: np.ndarray = 0.5 * np.linalg.norm(
        np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1
    )
    return area


def face_normals(vertices: np.ndarray, faces: np.ndarray, unit: bool = True) -> np.ndarray:
    """Face normals by the right-hand rule of each face's winding.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    unit : bool
        True: unit length (a degenerate face keeps its zero vector); False: the raw cross
        product ``(p1 - p0) x (p2 - p0)``, whose length is twice the face's area.

    Returns
    -------
    (m, 3) float64
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    if not unit:
        return n
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.where(ln > 0, ln, 1.0)


def _cross_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of (3, m) component-major arrays (faster than np.cross on (m, 3))."""
    return np.stack(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def _face_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(3, m) float64 face normals as wound, length = 2 * area (component-major)."""
    vt = np.ascontiguousarray(v.T)
    p0 = vt[:, f[:, 0]]
    return _cross_rows(vt[:, f[:, 1]] - p0, vt[:, f[:, 2]] - p0)


def _accumulate(f: np.ndarray, per_face: np.ndarray, n: int) -> np.ndarray:
    """(n, 3) sum of a per-face (3, m) vector over the faces around each vertex."""
    idx = f.ravel()
    out = np.empty((n, 3))
    for c in range(3):  # three bincounts: much faster than np.add.at
        out[:, c] = np.bincount(idx, weights=np.repeat(per_face[c], 3), minlength=n)
    return out


def vertex_normal_sums(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Sum of the raw face normals (length 2 x area) around each vertex.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64

    Returns
    -------
    (n, 3) float64
        Zero for a vertex on no face.
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    return _accumulate(f, _face_normals(v, f), len(v))


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64

    Returns
    -------
    (n, 3) float64
        Unit length; zero for a vertex on no face of positive area.
    """
    vn = vertex_normal_sums(*check_mesh_arrays(vertices, faces))
    norm = np.sqrt(np.einsum("ij,ij->i", vn, vn))
    out: np.ndarray = vn / np.where(norm > 0, norm, 1.0)[:, None]
    return out


def _edge_faces(topo: EdgeTopology, m: int) -> np.ndarray:
    """(k, 2) int64: the two faces of each edge, ``-1`` for a border edge.

    Of an edge with more than two faces (non-manifold), the two whose half-edges come first
    in corner-major order (``c * m + t``); the first face is likewise the one whose
    half-edge comes first in that order.
    """
    count = topo.count
    start = np.cumsum(count) - count
    he = topo.he_order
    cm = (he % 3) * np.int64(m) + he // 3  # corner-major index of each sorted half-edge
    k = len(count)
    ef = np.full((k, 2), -1, np.int64)
    ef[:, 0] = he[start] // 3
    two = np.flatnonzero(count == 2)
    if two.size:
        a, b = start[two], start[two] + 1
        swap = cm[b] < cm[a]
        ef[two, 0] = np.where(swap, he[b], he[a]) // 3
        ef[two, 1] = np.where(swap, he[a], he[b]) // 3
    many = np.flatnonzero(count > 2)
    if many.size:
        eid = np.repeat(many, count[many])
        idx = np.concatenate([np.arange(start[e], start[e] + count[e]) for e in many.tolist()])
        order = np.lexsort((cm[idx], eid))
        idx, eid = idx[order], eid[order]
        lead = np.ones(len(eid), bool)
        lead[1:] = eid[1:] != eid[:-1]
        pos = np.flatnonzero(lead)
        ef[eid[pos], 0] = he[idx[pos]] // 3
        ef[eid[pos], 1] = he[idx[pos + 1]] // 3
    return ef


def mesh_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique undirected edges and, for each, its (up to) two incident faces.

    Parameters
    ----------
    faces : (m, 3) int64

    Returns
    -------
    edges : (e, 2) int64
        Sorted vertex pairs, rows sorted.
    edge_faces : (e, 2) int64
        Two incident faces per edge, ``-1`` for a border edge (for non-manifold
        edges two of the incident faces).
    """
    f = np.asarray(faces, dtype=np.int64)
    topo = edge_topology(f, int(f.max()) + 1 if f.size else 0)
    return topo.edges, _edge_faces(topo, f.shape[0])


@dataclass(frozen=True)
class DualGraph:
    """Face adjacency of a triangle mesh across shared edges (its dual graph).

    Attributes
    ----------
    fa, fb : (k,) int64
        The two faces of each interior mesh edge (one arc per edge).
    ea, eb : (k,) int64
        The endpoints (vertices) of that shared edge.
    step : (k,) float64
        Distance between the two face centroids in mm (the arc length used for
        the geodesic band).
    nbr : (m, 3) int64
        Neighbouring face across each face's edges, ``-1`` padded (border edge).
    arc_of : (m, 3) int64
        Arc index of each entry of ``nbr``, ``-1`` padded.
    centroids : (m, 3) float64
    """

    fa: np.ndarray
    fb: np.ndarray
    ea: np.ndarray
    eb: np.ndarray
    step: np.ndarray
    nbr: np.ndarray
    arc_of: np.ndarray
    centroids: np.ndarray

    @property
    def n_faces(self) -> int:
        return int(self.nbr.shape[0])


def _dual_graph(v: np.ndarray, f: np.ndarray, topo: EdgeTopology) -> DualGraph:
    m = f.shape[0]
    edges = topo.edges
    ef = _edge_faces(topo, m)
    inner = (ef[:, 1] >= 0) & (ef[:, 0] != ef[:, 1])
    fa, fb = ef[inner, 0], ef[inner, 1]
    ea, eb = edges[inner, 0], edges[inner, 1]
    cen = (v[f[:, 0]] + v[f[:, 1]] + v[f[:, 2]]) / 3.0
    step = np.linalg.norm(cen[fa] - cen[fb], axis=1)
    arc_id = np.where(inner, np.cumsum(inner) - 1, -1)
    own = np.tile(np.arange(m), 3)
    e_of = topo.he_edge.reshape(m, 3).T.ravel()  # edge of half-edge c * m + t
    a0, a1 = ef[e_of, 0], ef[e_of, 1]
    other = np.where(a0 == own, a1, a0)
    ok = inner[e_of] & (other != own)
    nbr = np.where(ok, other, -1).reshape(3, m).T.copy()
    arc_of = np.where(ok, arc_id[e_of], -1).reshape(3, m).T.copy()
    return DualGraph(fa, fb, ea, eb, step, nbr, arc_of, cen)


def dual_graph(vertices: np.ndarray, faces: np.ndarray) -> DualGraph:
    """Build the dual graph of a mesh (see :class:`DualGraph`).

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64

    Returns
    -------
    DualGraph
        Non-manifold edges contribute one arc between two of their faces;
        degenerate faces (a repeated corner) no self-arc.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    return _dual_graph(v, f, edge_topology(f, int(f.max()) + 1 if f.size else 0))


class MeshTopology:
    """Topology and per-face quantities of one triangle mesh, each computed on first use.

    Parameters
    ----------
    vertices : (n, 3) float64
        Millimetres.
    faces : (m, 3) int64
        Indices into ``vertices``.

    Attributes
    ----------
    edge_topology : EdgeTopology
        Unique edges, half-edge -> edge map, use counts (one sort of the half-edges).
    edges : (k, 2) int64
        Unique undirected edges, smaller vertex first, rows sorted.
    edge_count : (k,) int64
        Faces per edge (1 = border, 2 = interior, more = non-manifold).
    edge_faces : (k, 2) int64
        The (up to) two faces of each edge, ``-1`` for a border edge.
    face_adjacency : (a, 2) int64
        Pairs of faces sharing an edge used by exactly two faces (as
        ``trimesh.Trimesh.face_adjacency`` on a manifold mesh).
    boundary_edges : (b, 2) int64
    boundary_vertices : (n,) bool
    face_areas : (m,) float64
        mm².
    face_normals : (m, 3) float64
        Unit normals (zero for a degenerate face).
    dual_graph : DualGraph
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64)
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise ValueError(f"faces must have shape (m, 3), got {self.faces.shape}")

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    @cached_property
    def edge_topology(self) -> EdgeTopology:
        return edge_topology(self.faces, self.n_vertices)

    @property
    def edges(self) -> np.ndarray:
        return self.edge_topology.edges

    @property
    def edge_count(self) -> np.ndarray:
        return self.edge_topology.count

    @cached_property
    def edge_faces(self) -> np.ndarray:
        return _edge_faces(self.edge_topology, self.n_faces)

    @cached_property
    def face_adjacency(self) -> np.ndarray:
        fa, fb, _ = self.edge_topology.face_pairs()
        return np.stack([fa, fb], axis=1)

    @cached_property
    def boundary_edges(self) -> np.ndarray:
        border: np.ndarray = self.edges[self.edge_count == 1]
        return border

    @cached_property
    def boundary_vertices(self) -> np.ndarray:
        return self.edge_topology.boundary_vertices(self.n_vertices)

    @cached_property
    def face_areas(self) -> np.ndarray:
        return face_areas(self.vertices, self.faces)

    @cached_property
    def face_normals(self) -> np.ndarray:
        return face_normals(self.vertices, self.faces)

    @cached_property
    def dual_graph(self) -> DualGraph:
        return _dual_graph(self.vertices, self.faces, self.edge_topology)
