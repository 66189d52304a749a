"""Iso-loops of a scalar field on a local mesh region, and the vote that picks one (paper 001 §4.4).

For a level ``t`` the candidate is the boundary of the superlevel set
``{φ >= t}`` grown from the feature points, with its holes filled; it counts only
when that set stays inside the local sphere and off the scan's border, i.e. when
the iso-line closes around the tooth.  Each segment of a candidate loop votes
with its length times the field's gradient on its face, and the loop with the
highest mean vote wins: with the concavity-damped weights the field is steep
exactly in the creases around a tooth, so a loop that runs in a crease all the way
round collects the most.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree

__all__ = [
    "LocalMesh",
    "local_mesh",
    "Loop",
    "candidate_loops",
    "order_loop",
    "LEVELS",
    "maximin_paths",
]

#: iso-levels sampled between the background (0) and the tooth (1)
LEVELS = tuple(np.round(np.arange(0.1, 0.91, 0.1), 3))


@dataclass
class LocalMesh:
    """A region of the working mesh with local indices.

    Attributes
    ----------
    ids : (r,) int64
        Working vertex ids (sorted).
    faces : (q,) int64 and tri : (q, 3) int64
        Working face ids whose three vertices are in the region, and their corners
        in local indices.
    edges : (e, 2) int64
        Local edges of those faces.
    rim : (r,) bool
        Vertices with a neighbour outside the region, or on the scan's border.
    inside : (r,) bool
        Vertices inside the extraction sphere.
    """

    ids: np.ndarray
    faces: np.ndarray
    tri: np.ndarray
    edges: np.ndarray
    rim: np.ndarray
    inside: np.ndarray

    def components(self, mask: np.ndarray) -> np.ndarray:
        """(r,) component label of each masked vertex over local edges (-1 elsewhere)."""
        e = self.edges
        keep = mask[e[:, 0]] & mask[e[:, 1]]
        r = len(self.ids)
        g = sp.coo_matrix((np.ones(int(keep.sum()), bool), (e[keep, 0], e[keep, 1])), shape=(r, r))
        _, lab = connected_components(g, directed=False)
        return np.where(mask, lab, -1)


def local_mesh(
    faces: np.ndarray,
    edges: np.ndarray,
    region: np.ndarray,
    inside: np.ndarray,
    border: np.ndarray,
    n_vertices: int,
) -> LocalMesh:
    """Cut a region out of the working mesh (masks over the whole mesh, no sorting).

    Parameters
    ----------
    faces : (l, 3) int64
        Working faces.
    edges : (e, 2) int64
        Unique edges of the working mesh.
    region : (r,) int64
        Sorted working vertex ids.
    inside : (r,) bool
        Which of them lie in the extraction sphere.
    border : (k,) bool
        Scan-border vertices of the working mesh.
    n_vertices : int
    """
    pos = np.full(n_vertices, -1, dtype=np.int64)
    pos[region] = np.arange(len(region))
    tri_all = pos[faces]
    full = (tri_all >= 0).all(axis=1)
    fids = np.flatnonzero(full)
    tri = tri_all[fids]
    pe = pos[edges]
    ina, inb = pe[:, 0] >= 0, pe[:, 1] >= 0
    rim = border[region].copy()
    rim[pe[ina & ~inb, 0]] = True
    rim[pe[inb & ~ina, 1]] = True
    return LocalMesh(
        ids=region,
        faces=fids,
        tri=tri,
        edges=pe[ina & inb],
        rim=rim,
        inside=np.asarray(inside, bool),
    )


@dataclass
class Loop:
    """One closed iso-loop candidate.

    Attributes
    ----------
    level : float
    member : (r,) bool
        Local vertices on the tooth side (holes filled).
    seg_a, seg_b : (s, 3) float64
        End points of the loop's segments (unordered).
    seg_edges : (s, 2, 2) int64
        The two crossed local edges ``(in, out)`` of each segment.
    length : float
    score : float
        Mean vote per unit length.
    concavity : float
        Length-weighted mean of ``max(-H, 0)`` along the loop (1/mm).
    """

    level: float
    member: np.ndarray
    seg_a: np.ndarray
    seg_b: np.ndarray
    seg_edges: np.ndarray
    length: float
    score: float
    concavity: float = 0.0


def maximin_paths(edges: np.ndarray, vals: np.ndarray, sources: np.ndarray) -> np.ndarray:
    """(r,) for each vertex the best, over paths from any source, of the lowest ``vals`` on
    the path.

    ``maximin >= t`` is the set of vertices joined to a source inside ``{vals >= t}``, for
    every ``t`` at once: read off the maximum spanning tree of the edges weighted by
    the lower value of their ends (one tree instead of one connected-components pass
    per level).  -inf where no path exists.

    Parameters
    ----------
    edges : (e, 2) int64
        Undirected edges between local vertices ``0..r-1``.
    vals : (r,) float64
        Finite values.
    sources : (s,) int64
        Local vertex ids (at least one).
    """
    r = len(vals)
    src = np.unique(np.asarray(sources, dtype=np.int64))
    # a virtual root joined to every source, standing above every value
    ea = np.concatenate([edges[:, 0], np.full(len(src), r)])
    eb = np.concatenate([edges[:, 1], src])
    v_ext = np.append(np.asarray(vals, dtype=np.float64), np.inf)
    w = np.minimum(v_ext[ea], v_ext[eb])
    # maximum spanning tree = minimum spanning tree of a strictly positive reversal
    top = float(w.max()) if w.size else 0.0
    g = sp.csr_matrix((1.0 + top - w, (ea, eb)), shape=(r + 1, r + 1))
    order, pred = breadth_first_order(
        minimum_spanning_tree(g), r, directed=False, return_predecessors=True
    )
    child = order[1:]
    val = np.full(r + 1, -np.inf)
    val[r] = np.inf
    val[child] = np.minimum(v_ext[child], v_ext[pred[child]])
    anc = np.arange(r + 1)
    anc[child] = pred[child]
    # pointer jumping: each step halves the distance to the root, keeping the minimum
    for _ in range(int(np.ceil(np.log2(r + 2))) + 1):
        val = np.minimum(val, val[anc])
        nxt = anc[anc]
        if (nxt == anc).all():
            break
        anc = nxt
    out = np.full(r, -np.inf)
    out[child] = val[child]
    return out


def _face_gradient_norm(v: np.ndarray, tri: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """(q,) |∇φ| of the linear interpolant on each face."""
    p0, p1, p2 = v[tri[:, 0]], v[tri[:, 1]], v[tri[:, 2]]
    e1, e2 = p1 - p0, p2 - p0
    d1 = phi[tri[:, 1]] - phi[tri[:, 0]]
    d2 = phi[tri[:, 2]] - phi[tri[:, 0]]
    n = np.cross(e1, e2)
    a2 = np.einsum("ij,ij->i", n, n)
    # grad = (d1 * (e2 x n) ... ) / |n|^2 with the standard formula
    g = (d1[:, None] * np.cross(n, e2) - d2[:, None] * np.cross(n, e1)) / np.where(
        a2 > 0, a2, np.inf
    )[:, None]
    return np.asarray(np.sqrt(np.einsum("ij,ij->i", g, g)))


def _segments(
    v: np.ndarray, tri: np.ndarray, phi: np.ndarray, member: np.ndarray, t: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Segments of the boundary of ``member``: (a, b, face index, crossed edges)."""
    m = member[tri]
    cnt = m.sum(axis=1)
    mixed = np.flatnonzero((cnt == 1) | (cnt == 2))
    if mixed.size == 0:
        return np.zeros((0, 3)), np.zeros((0, 3)), mixed, np.zeros((0, 2, 2), np.int64)
    tm = tri[mixed]
    mm = m[mixed]
    # rotate each face so that corner 0 is the odd one out
    odd = np.where(cnt[mixed] == 1, np.argmax(mm, axis=1), np.argmin(mm, axis=1))
    rot = np.stack([odd, (odd + 1) % 3, (odd + 2) % 3], axis=1)
    tr = np.take_along_axis(tm, rot, axis=1)
    o, p, q = tr[:, 0], tr[:, 1], tr[:, 2]
    o_in = member[o]

    def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        fa, fb = phi[a], phi[b]
        den = np.where(np.abs(fb - fa) > 1e-15, fb - fa, 1e-15)
        s = np.clip((t - fa) / den, 0.0, 1.0)
        return np.asarray(v[a] + s[:, None] * (v[b] - v[a]))

    pa, pb = cross(o, p), cross(o, q)
    ina = np.where(o_in, o, p)
    outa = np.where(o_in, p, o)
    inb = np.where(o_in, o, q)
    outb = np.where(o_in, q, o)
    edges = np.stack([np.stack([ina, outa], 1), np.stack([inb, outb], 1)], axis=1)
    return pa, pb, mixed, edges


def candidate_loops(
    lm: LocalMesh,
    v: np.ndarray,
    phi: np.ndarray,
    seeds: np.ndarray,
    outside: np.ndarray,
    levels: tuple[float, ...] = LEVELS,
    crease: np.ndarray | None = None,
) -> list[Loop]:
    """Closed iso-loops around the seeds, one per level at most, each with its vote.

    ``crease`` : (r,) float64, optional — mean curvature of the local vertices; fills
    :attr:`Loop.concavity`.

    Parameters
    ----------
    lm : LocalMesh
    v : (r, 3) float64
        Local vertex positions.
    phi : (r,) float64
    seeds : (s,) int64
        Local ids of the feature points (the tooth side).
    outside : (b,) int64
        Local ids of the background points.
    levels : tuple of float

    Returns
    -------
    list of Loop
        Possibly empty (no level closes inside the sphere).
    """
    grad = _face_gradient_norm(v, lm.tri, phi)
    top = seeds[np.argmax(phi[seeds])]
    out: list[Loop] = []
    # the component of the top in {phi >= t}, for every level at once
    reach = maximin_paths(lm.edges, phi, np.array([top]))
    outer_src = np.union1d(np.flatnonzero(lm.rim | ~lm.inside), outside)
    filled: np.ndarray | None = None
    for t in levels:
        if not phi[top] >= t:
            continue
        member = reach >= t
        if not member[seeds].mean() >= 0.8 or member[outside].any():
            continue
        if (member & ~lm.inside).any() or (member & lm.rim).any():
            continue  # the set leaks out of the sphere: the iso-line does not close there
        # fill holes: complement components that touch neither the rim nor the background
        # (a connected set with Euler characteristic V - E + F = 1 is a disk: none)
        e_in = member[lm.edges[:, 0]] & member[lm.edges[:, 1]]
        f_in = member[lm.tri].all(axis=1)
        if int(member.sum()) - int(e_in.sum()) + int(f_in.sum()) != 1:
            # the holes are what no path below t joins to the rim or the background:
            # with minimax = -maximin(-reach) from those, the filled set is minimax >= t
            if filled is None:
                filled = (
                    -maximin_paths(lm.edges, -np.maximum(reach, -1.0), outer_src)
                    if outer_src.size
                    else np.full(len(phi), np.inf)
                )
            member = member | (filled >= t)
        pa, pb, fidx, edges = _segments(v, lm.tri, phi, member, t)
        if fidx.size < 3:
            continue
        seg = np.linalg.norm(pb - pa, axis=1)
        length = float(seg.sum())
        if length <= 0:
            continue
        score = float((seg * grad[fidx]).sum() / length)
        conc = 0.0
        if crease is not None:
            c = np.maximum(-crease, 0.0)
            cs = 0.25 * (
                c[edges[:, 0, 0]] + c[edges[:, 0, 1]] + c[edges[:, 1, 0]] + c[edges[:, 1, 1]]
            )
            conc = float((seg * cs).sum() / length)
        out.append(Loop(float(t), member, pa, pb, edges, length, score, conc))
    return out


def order_loop(loop: Loop) -> tuple[np.ndarray, bool]:
    """The loop's points in order along it.

    Returns
    -------
    points : (k, 3) float64
        One point per crossed edge, in loop order (the longest cycle when the
        boundary has several).
    closed : bool
        Whether that cycle closes.
    """
    e = loop.seg_edges  # (s, 2, 2): two crossed edges per segment
    s = len(e)
    keys = (e[:, :, 0] * (1 << 31) + e[:, :, 1]).ravel()
    uk, node = np.unique(keys, return_inverse=True)
    node = node.reshape(s, 2)
    pts = np.empty((len(uk), 3))
    pts[node[:, 0]] = loop.seg_a
    pts[node[:, 1]] = loop.seg_b
    nbr: list[list[int]] = [[] for _ in range(len(uk))]
    for a, b in node.tolist():
        nbr[a].append(b)
        nbr[b].append(a)
    seen = np.zeros(len(uk), bool)
    best: list[int] = []
    best_closed = False
    for start in range(len(uk)):
        if seen[start]:
            continue
        path = [start]
        seen[start] = True
        prev, cur = -1, start
        closed = False
        while True:
            nxt = [w for w in nbr[cur] if w != prev]
            if not nxt:
                break
            w = nxt[0]
            if w == start:
                closed = True
                break
            if seen[w]:
                break
            seen[w] = True
            path.append(w)
            prev, cur = cur, w
        if len(path) > len(best):
            best, best_closed = path, closed and all(len(nbr[k]) == 2 for k in path)
    return pts[np.asarray(best, dtype=np.int64)], best_closed
