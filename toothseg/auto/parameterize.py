"""Harmonic map of a disk-like scan onto a 4:1 rectangle (paper 000, Sec. 3.1).

Conventions
-----------
* The boundary loop is ordered as the face winding runs along it (interior on
  the left, i.e. counter-clockwise seen from the side the normals point to).
* The two arch ends (Eq. 2, farthest geodesic pair on the boundary, found by
  a double Dijkstra sweep over the edge graph) are pinned to the midpoints of
  the short sides: ``ends[0]`` -> (0, 0.5), ``ends[1]`` -> (aspect, 0.5).
* The other boundary vertices are placed by arc length along the rectangle's
  perimeter: each boundary half (end to end) walks half a short side, a long
  side and half a short side.  The LONGER half (the buccal / labial rim of an
  arch) goes along ``v = 0``, the shorter (lingual) half along ``v = 1``; the
  direction of ``u`` follows so that the loop's orientation is preserved,
  i.e. the uv triangles have positive signed area.
* Interior vertices solve the harmonic system of Eq. 3-5 with the Eq. 4 spring
  constants, which are proportional to the cotangent weights
  (``kappa = 4 (cot a + cot b)``; the factor does not matter).  Interior edges
  with a non-positive cotangent weight (obtuse opposite angles) are switched,
  per edge, to a symmetrised mean-value weight (Floater), which is always
  positive.  All weights being positive and the boundary convex, the discrete
  map is an embedding (Tutte / Floater) and the matrix is symmetric positive
  definite.
* Degeneracies: a triangle with all three vertices on the same rectangle side
  (an "ear", or a fan whose rim is all boundary) necessarily collapses to zero
  area.  Such triangles only exist across a *chord*, an interior edge joining
  two boundary vertices.  :func:`toothseg.auto.trim.trim_to_arch` cuts the small
  side of every chord away, so on its output this cannot happen;
  ``Parameterization.same_side_chords`` counts the chords whose two ends
  landed on the same side (each gives collapsed triangles, counted in
  ``flipped``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph
from scipy.sparse.linalg import splu

from toothseg.errors import InvalidMeshError, NotAJawError
from toothseg.geometry.curvature import _check, _cotangents, _edge_cotan_weights
from toothseg.geometry.topology import EdgeTopology, edge_topology, face_areas, half_edge_ends

__all__ = [
    "Parameterization",
    "harmonic_rectangle",
    "count_flipped",
    "boundary_loop",
    "arch_ends",
    "rectangle_boundary",
    "signed_areas",
]


@dataclass
class Parameterization:
    """Result of :func:`harmonic_rectangle`.

    Attributes
    ----------
    uv : (n, 2) float64
        ``u`` in [0, aspect], ``v`` in [0, 1].
    ends : (2,) int64
        Vertex ids pinned to (0, 0.5) and (aspect, 0.5).
    boundary : (b,) int64
        Ordered boundary loop, starting at ``ends[0]``, in face-winding order.
    solver : str
        ``"superlu-colamd"``, ``"pyamg-cg"`` (smoothed-aggregation V-cycle
        preconditioned CG to a relative residual of 1e-6), ``"pyamg-cg(tight)"``
        (the first CG pass left flipped triangles and was continued to 1e-11)
        or ``"pyamg-cg+superlu"`` (even that did not remove them; solved
        directly).
    weights : str
        ``"cotan"`` or ``"cotan+mvc(k)"`` with ``k`` edges switched.
    flipped : int
        Triangles with non-positive signed area in uv (see :func:`count_flipped`).
    ends_method : str
        ``"eq2"`` (farthest geodesic pair, agrees with the arch) or
        ``"arch-extremes"`` (Eq. 2 disagreed with the arch and was replaced).
    same_side_chords : int
        Interior edges with both ends on the same rectangle side.
    """

    uv: np.ndarray
    ends: np.ndarray
    boundary: np.ndarray
    solver: str
    weights: str
    flipped: int
    ends_method: str = "eq2"
    same_side_chords: int = 0


# --------------------------------------------------------------------------- utilities


def signed_areas(uv: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Signed areas (m,) float64 of the uv triangles (positive = counter-clockwise)."""
    uv = np.asarray(uv, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    u, w = np.ascontiguousarray(uv[:, 0]), np.ascontiguousarray(uv[:, 1])
    ua, wa = u[f[:, 0]], w[f[:, 0]]
    result: np.ndarray = 0.5 * (
        (u[f[:, 1]] - ua) * (w[f[:, 2]] - wa) - (w[f[:, 1]] - wa) * (u[f[:, 2]] - ua)
    )
    return result


def count_flipped(uv: np.ndarray, faces: np.ndarray) -> int:
    """Number of uv triangles that are flipped or collapsed.

    The orientation of the majority (by count) is taken as correct; a face is
    counted when its signed area is ``<= 0`` relative to that orientation, so
    zero-area (collapsed) triangles count too.

    Parameters
    ----------
    uv : (n, 2) float64
    faces : (m, 3) int64
    """
    uv = np.asarray(uv, dtype=np.float64)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise InvalidMeshError(f"uv must have shape (n, 2), got {uv.shape}")
    s = signed_areas(uv, faces)
    sign = 1.0 if (s > 0).sum() >= (s < 0).sum() else -1.0
    return int(((s * sign) <= 0).sum())


def _graph_from_edges(v: np.ndarray, e: np.ndarray) -> sp.csr_matrix:
    """Symmetric (n, n) CSR edge graph weighted by 3-D edge length."""
    n = v.shape[0]
    d = v[e[:, 0]] - v[e[:, 1]]
    w = np.sqrt(np.einsum("ij,ij->i", d, d))
    w = np.maximum(w, 1e-12)  # csgraph treats explicit zeros as missing edges
    rows = np.concatenate([e[:, 0], e[:, 1]])
    cols = np.concatenate([e[:, 1], e[:, 0]])
    return sp.csr_matrix((np.concatenate([w, w]), (rows, cols)), shape=(n, n))


def _edge_graph(v: np.ndarray, f: np.ndarray) -> sp.csr_matrix:
    return _graph_from_edges(v, edge_topology(f, v.shape[0]).edges)


def boundary_loop(
    faces: np.ndarray, n_vertices: int, topology: EdgeTopology | None = None
) -> np.ndarray:
    """The single boundary loop of a disk, ordered along the face winding.

    Parameters
    ----------
    faces : (m, 3) int64
    n_vertices : int
    topology : EdgeTopology, optional
        :func:`toothseg.geometry.curvature.edge_topology` of ``faces``, if known.

    Returns
    -------
    loop : (b,) int64
        Vertex ids; consecutive entries (cyclically) are boundary edges
        oriented as in their face.

    Raises
    ------
    NotAJawError
        No boundary (closed surface), several loops, or a non-manifold
        boundary (a vertex with more than one outgoing boundary edge).
    """
    f = np.asarray(faces, dtype=np.int64)
    topo = edge_topology(f, n_vertices) if topology is None else topology
    hb = np.flatnonzero(topo.count[topo.he_edge] == 1)
    if len(hb) == 0:
        raise NotAJawError("the surface is closed (no boundary); an intraoral scan must be open")
    tails, heads = half_edge_ends(f)
    src, dst = tails[hb], heads[hb]
    if (
        np.bincount(src, minlength=n_vertices).max() > 1
        or np.bincount(dst, minlength=n_vertices).max() > 1
    ):
        raise NotAJawError(
            "non-manifold boundary: a vertex has several boundary edges (repair first)"
        )
    # list ranking by pointer jumping (vectorised walk along the loop)
    b = len(src)
    pos = -np.ones(n_vertices, dtype=np.int64)
    pos[src] = np.arange(b)
    nxt = pos[dst]
    if (nxt < 0).any():
        raise NotAJawError("open boundary chain (inconsistent face winding?)")
    start = int(np.argmin(src))
    # break the cycle before `start`: find the edge whose next is start
    nx = nxt.copy()
    last = int(np.flatnonzero(nx == start)[0])
    nx[last] = -1
    rank = np.where(nx >= 0, 1, 0).astype(np.int64)  # distance to the end of the chain
    ptr = nx.copy()
    while (ptr >= 0).any():
        ok = ptr >= 0
        rank[ok] += rank[ptr[ok]]
        p2 = np.full_like(ptr, -1)
        p2[ok] = ptr[ptr[ok]]
        ptr = p2
    # start has rank b-1 iff all b edges form one chain
    if rank[start] != b - 1:
        raise NotAJawError("the mesh boundary has several loops (holes must be filled first)")
    order = np.empty(b, dtype=np.int64)
    order[b - 1 - rank] = src
    return order


def _lateral_axis(points2: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Left-right axis of a U-shaped arch in its occlusal plane (2-D, unit).

    The symmetry axis of a U crosses the arch once (at the incisors), the
    lateral axis twice; of the two principal directions, the lateral axis is
    the one for which the points near the perpendicular line through the
    centroid lie on one side only.
    """
    c = (points2 * weights[:, None]).sum(0) / weights.sum()
    p = points2 - c
    cov = (p * weights[:, None]).T @ p / weights.sum()
    _, vec = np.linalg.eigh(cov)
    best, score_best = vec[:, 1], -1.0
    for k in (1, 0):
        lat, other = vec[:, k], vec[:, 1 - k]
        x, y = p @ lat, p @ other
        band = np.abs(x) < 0.1 * (np.ptp(x) + 1e-12)
        if band.sum() < 3:
            continue
        score = abs(float(np.average(np.sign(y[band]), weights=weights[band])))
        if score > score_best + 0.2 or (k == 1 and score_best < 0):
            best, score_best = lat, score
    return best


def arch_ends(
    vertices: np.ndarray,
    faces: np.ndarray,
    loop: np.ndarray,
    graph: sp.csr_matrix | None = None,
    boundary_mask: np.ndarray | None = None,
) -> tuple[np.ndarray, str, np.ndarray]:
    """The two arch ends on the boundary: Eq. 2, checked against the arch.

    Eq. 2 (farthest geodesic pair on the boundary) is approximated by a double
    Dijkstra sweep on the edge graph.  The pair is accepted when its two
    vertices project onto opposite extremes of the arch's lateral axis in the
    occlusal plane (each within 25 % of the lateral extent of the boundary
    from its extreme).  Otherwise the boundary vertices extreme along the
    lateral axis are returned instead.

    Returns
    -------
    ends : (2,) int64
    method : str
        ``"eq2"`` or ``"arch-extremes"``.
    radial : (n,) float64
        Distance of each vertex from the area-weighted centroid in the
        occlusal plane (large on the buccal rim of an arch).
    """
    from toothseg.auto.trim import occlusal_axis  # local import: trim imports this module

    v, f = vertices, faces
    g = _edge_graph(v, f) if graph is None else graph
    d0 = csgraph.dijkstra(g, indices=int(loop[0]))
    a = int(loop[np.argmax(d0[loop])])
    da = csgraph.dijkstra(g, indices=a)
    b = int(loop[np.argmax(da[loop])])
    db = csgraph.dijkstra(g, indices=b)
    a2 = int(loop[np.argmax(db[loop])])
    if db[a2] > da[b] * (1 + 1e-9):
        a = a2
    ends = np.array([a, b], dtype=np.int64)

    z = occlusal_axis(v, f, boundary_mask=boundary_mask)
    tmp = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(z, tmp)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(z, e1)
    p2 = np.stack([v @ e1, v @ e2], axis=1)
    fa = 2.0 * face_areas(v, f)
    w = np.bincount(f.ravel(), weights=np.repeat(fa, 3), minlength=len(v)) + 1e-12
    lat = _lateral_axis(p2, w)
    radial = np.linalg.norm(p2 - (p2 * w[:, None]).sum(0) / w.sum(), axis=1)
    x = p2[loop] @ lat
    lo, hi = x.min(), x.max()
    ext = hi - lo
    xa, xb = p2[a] @ lat, p2[b] @ lat
    ok = ext > 0 and (
        (xa - lo < 0.25 * ext and hi - xb < 0.25 * ext)
        or (xb - lo < 0.25 * ext and hi - xa < 0.25 * ext)
    )
    if ok:
        return ends, "eq2", radial
    ext_ends = np.array([int(loop[np.argmin(x)]), int(loop[np.argmax(x)])], dtype=np.int64)
    return ext_ends, "arch-extremes", radial


def rectangle_boundary(
    vertices: np.ndarray,
    loop: np.ndarray,
    ends: np.ndarray,
    aspect: float = 4.0,
    buccal_score: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Place the boundary loop on the rectangle by arc length.

    The boundary half with the larger mean ``buccal_score`` (per vertex, e.g.
    the distance from the arch centre in the occlusal plane) goes to
    ``v = 0``; without scores, the longer half does.

    Returns
    -------
    loop : (b,) int64
        The loop rotated to start at the returned ``ends[0]``.
    ends : (2,) int64
        Possibly swapped so that the longer half goes along ``v = 0``.
    uv : (b, 2) float64
        Positions of ``loop`` on the rectangle boundary.
    """
    v = np.asarray(vertices, dtype=np.float64)
    a, b = int(ends[0]), int(ends[1])
    seg = np.linalg.norm(v[np.roll(loop, -1)] - v[loop], axis=1)
    seg_by_vertex = np.zeros(len(v))
    seg_by_vertex[loop] = seg + 1e-12

    def seg_of(ids: np.ndarray) -> np.ndarray:
        result: np.ndarray = seg_by_vertex[ids]
        return result

    def halves(start: int, stop: int) -> tuple[np.ndarray, int, float, float]:
        i0 = int(np.flatnonzero(loop == start)[0])
        lp = np.roll(loop, -i0)
        sg = np.roll(seg, -i0)
        k = int(np.flatnonzero(lp == stop)[0])
        return lp, k, float(sg[:k].sum()), float(sg[k:].sum())

    lp, k, l1, l2 = halves(a, b)
    if buccal_score is None:
        first_is_buccal = l1 >= l2
    else:
        s1 = float(np.average(buccal_score[lp[:k]], weights=seg_of(lp[:k]))) if k else 0.0
        s2 = float(np.average(buccal_score[lp[k:]], weights=seg_of(lp[k:])))
        first_is_buccal = s1 >= s2
    if not first_is_buccal:  # the half walked first (a -> b along the winding) goes to v = 0
        a, b = b, a
        lp, k, l1, l2 = halves(a, b)
    sg = np.linalg.norm(v[np.roll(lp, -1)] - v[lp], axis=1)
    cum = np.concatenate([[0.0], np.cumsum(sg)])[:-1]
    per = aspect + 1.0  # half perimeter: 0.5 + aspect + 0.5
    s = np.empty(len(lp))
    s[:k] = cum[:k] / max(l1, 1e-300) * per
    s[k:] = (cum[k:] - l1) / max(l2, 1e-300) * per
    uv = np.empty((len(lp), 2))
    # first half: (0, .5) -> (0, 0) -> (A, 0) -> (A, .5)
    t = s[:k]
    uv[:k, 0] = np.clip(t - 0.5, 0.0, aspect)
    uv[:k, 1] = np.where(t < 0.5, 0.5 - t, np.where(t > 0.5 + aspect, t - 0.5 - aspect, 0.0))
    # second half: (A, .5) -> (A, 1) -> (0, 1) -> (0, .5)
    t = s[k:]
    uv[k:, 0] = aspect - np.clip(t - 0.5, 0.0, aspect)
    uv[k:, 1] = np.where(
        t < 0.5, 0.5 + t, np.where(t > 0.5 + aspect, 1.0 - (t - 0.5 - aspect), 1.0)
    )
    return lp, np.array([a, b], dtype=np.int64), uv


def _side_id(uvb: np.ndarray, aspect: float) -> np.ndarray:
    """(b, 4) bool: boundary point lies on side [u=0, v=0, u=A, v=1]."""
    eps = 1e-12
    return np.stack(
        [uvb[:, 0] <= eps, uvb[:, 1] <= eps, uvb[:, 0] >= aspect - eps, uvb[:, 1] >= 1 - eps],
        axis=1,
    )


def _mvc_edge_weights(
    cot: np.ndarray, l2: np.ndarray, area: np.ndarray, topo: EdgeTopology
) -> np.ndarray:
    """(k,) symmetrised, dimensionless mean-value weight per edge: mean of
    tan(theta/2) over the (up to four) corner angles adjacent to the edge at
    its two end points.

    ``tan(theta/2) = sin / (1 + cos) = |cross| / (|e1||e2| + dot)``; at corner
    ``k`` the two edges are those opposite corners ``k+1`` and ``k+2``.
    """
    dbl = 2.0 * area
    dots = cot * dbl[:, None]
    ln = np.sqrt(l2)
    nn = ln[:, [1, 2, 0]] * ln[:, [2, 0, 1]]
    t = dbl[:, None] / np.maximum(nn + dots, 1e-300)
    # half-edge (c, c+1) touches corners c and c+1
    per_he = (t + t[:, [1, 2, 0]]).ravel()
    k = len(topo.edges)
    result: np.ndarray = np.bincount(topo.he_edge, weights=per_he, minlength=k) / (
        2.0 * np.maximum(topo.count, 1)
    )
    return result


_AMG_TOL = 1e-6  # relative residual of the first pyamg-CG pass (flips are checked after it)
_AMG_TOL_TIGHT = 1e-11  # warm-started second pass when the first leaves flips


def _solve(
    A: sp.csr_matrix,
    rhs: np.ndarray,
    method: str,
    x0: np.ndarray | None = None,
    tol: float = _AMG_TOL,
) -> tuple[np.ndarray, str, Any]:
    """Solve ``A x = rhs`` (two columns).  Returns ``(x, solver name, pyamg hierarchy or None)``."""
    if method == "pyamg":
        import pyamg

        # "local" Jacobi weighting of the prolongation smoother: a Gershgorin bound instead
        # of an Arnoldi estimate of the spectral radius (setup 0.12 s instead of 0.36 s at
        # 114k unknowns, one more CG iteration)
        ml = pyamg.smoothed_aggregation_solver(A, smooth=("jacobi", {"weighting": "local"}))
        for lvl in ml.levels:  # coarse levels come as 1x1-block BSR: CSR kernels are faster
            for name in ("A", "P", "R"):
                M = getattr(lvl, name, None)
                if M is not None and sp.issparse(M) and M.format == "bsr":
                    setattr(lvl, name, M.tocsr())
        return _amg_solve(ml, rhs, x0, tol), "pyamg-cg", ml
    lu = splu(A.tocsc(), permc_spec="COLAMD")
    return lu.solve(rhs), "superlu-colamd", None


def _dot(a: np.ndarray, b: np.ndarray) -> float:
    # einsum, not np.dot: a multi-threaded OpenBLAS ddot costs a thread hand-off per call,
    # which on a busy machine made pyamg's own CG 3x slower with OMP_NUM_THREADS=2
    return float(np.einsum("i,i->", a, b))


def _vcycle(ml: Any, lvl: int, b: np.ndarray) -> np.ndarray:
    """One V-cycle of the pyamg hierarchy from a zero guess (pyamg's own cycle, without
    its residual-norm bookkeeping).
    """
    levels = ml.levels
    A = levels[lvl].A
    if lvl == len(levels) - 1:
        return np.asarray(ml.coarse_solver(A, b)).reshape(b.shape)
    L = levels[lvl]
    x = np.zeros_like(b)
    L.presmoother(A, x, b)
    xc = _vcycle(ml, lvl + 1, L.R @ (b - A @ x))
    x += L.P @ xc
    L.postsmoother(A, x, b)
    return x


def _amg_solve(
    ml: Any, rhs: np.ndarray, x0: np.ndarray | None, tol: float, maxiter: int = 300
) -> np.ndarray:
    """Preconditioned CG (one V-cycle as preconditioner) per column of ``rhs``, to a
    relative residual ``||b - A x|| <= tol ||b||``.
    """
    A = ml.levels[0].A
    out = np.zeros_like(rhs) if x0 is None else np.array(x0, dtype=np.float64)
    for k in range(rhs.shape[1]):
        b = np.ascontiguousarray(rhs[:, k])
        x = np.ascontiguousarray(out[:, k])
        r = b - A @ x
        stop = tol * np.sqrt(_dot(b, b))
        z = _vcycle(ml, 0, r)
        pdir = z.copy()
        rz = _dot(r, z)
        for _ in range(maxiter):
            if np.sqrt(_dot(r, r)) <= stop or rz == 0.0:
                break
            Ap = A @ pdir
            alpha = rz / _dot(pdir, Ap)
            x += alpha * pdir
            r -= alpha * Ap
            z = _vcycle(ml, 0, r)
            rz_new = _dot(r, z)
            pdir *= rz_new / rz
            pdir += z
            rz = rz_new
        out[:, k] = x
    return out


_SUPERLU_MAX_INNER = 20_000  # "auto": SuperLU up to here, pyamg CG above (pyamg wins from ~28k)


def harmonic_rectangle(
    vertices: np.ndarray,
    faces: np.ndarray,
    aspect: float = 4.0,
    solver: str = "auto",
    topology: EdgeTopology | None = None,
) -> Parameterization:
    """Harmonic map of a disk onto ``[0, aspect] x [0, 1]`` (paper 000, Eq. 2-5).

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
        A single disk: one boundary loop, consistently wound, holes filled.
        Vertices not referenced by any face are placed at (aspect/2, 0.5).
    aspect : float
        Width / height of the rectangle.
    solver : str
        ``"auto"`` (SuperLU-COLAMD up to 20k interior vertices, pyamg CG
        above), ``"superlu"`` or ``"pyamg"``.  An iterative solution that
        leaves flipped triangles (with an interior vertex) is refined to a
        tighter tolerance from where it stopped, and re-done with SuperLU if
        that does not remove them.
    topology : EdgeTopology, optional
        :func:`toothseg.geometry.curvature.edge_topology` of ``faces``, if known.

    Returns
    -------
    Parameterization

    Raises
    ------
    NotAJawError
        The mesh is not a disk with a single boundary loop.
    InvalidMeshError
        Malformed arrays.
    """
    v, f = _check(vertices, faces)
    if not aspect > 0:
        raise InvalidMeshError(f"aspect must be positive, got {aspect}")
    if solver not in ("auto", "superlu", "pyamg"):
        raise InvalidMeshError(f"solver must be 'auto', 'superlu' or 'pyamg', got {solver!r}")
    n = v.shape[0]
    topo = edge_topology(f, n) if topology is None else topology
    loop = boundary_loop(f, n, topo)
    isb = np.zeros(n, dtype=bool)
    isb[loop] = True
    e = topo.edges
    g = _graph_from_edges(v, e)
    ends, ends_method, radial = arch_ends(v, f, loop, g, boundary_mask=isb)
    loop, ends, uvb = rectangle_boundary(v, loop, ends, aspect, buccal_score=radial)

    # weights per edge: (cot a + cot b) / 2, Eq. 4 up to a factor 8
    cot, l2, area = _cotangents(v, f)
    w = _edge_cotan_weights(cot, topo)
    i, j = e[:, 0], e[:, 1]
    bad = (w <= 1e-8) & ~(isb[i] & isb[j])
    n_bad = int(bad.sum())
    weights = "cotan"
    if n_bad:
        w[bad] = _mvc_edge_weights(cot, l2, area, topo)[bad]
        w = np.maximum(w, 1e-8)  # never zero: keeps the graph connected and A SPD
        weights = f"cotan+mvc({n_bad})"

    used = np.zeros(n, dtype=bool)
    used[f.ravel()] = True
    inner = np.flatnonzero(used & ~isb)
    uv = np.empty((n, 2))
    uv[:] = (aspect / 2.0, 0.5)
    uv[loop] = uvb
    solver_used = "none"
    if len(inner):
        A, rhs = _dirichlet_system(w, e, isb, inner, uv)
        method = solver
        if method == "auto":
            method = "superlu" if len(inner) <= _SUPERLU_MAX_INNER else "pyamg"
        x, solver_used, ml = _solve(A, rhs, method)
        uv[inner] = x
        if method == "pyamg" and _solver_flips(uv, f, isb) > 0:
            x = _amg_solve(ml, rhs, x, _AMG_TOL_TIGHT)
            uv[inner] = x
            solver_used = "pyamg-cg(tight)"
            if _solver_flips(uv, f, isb) > 0:
                x, _, _ = _solve(A, rhs, "superlu")
                uv[inner] = x
                solver_used = "pyamg-cg+superlu"
    uv[:, 0] = np.clip(uv[:, 0], 0.0, aspect)
    uv[:, 1] = np.clip(uv[:, 1], 0.0, 1.0)

    # chords with both ends on the same side collapse their triangles
    side = _side_id(uvb, aspect)
    sid = np.zeros((n, 4), dtype=bool)
    sid[loop] = side
    ch = e[(topo.count == 2) & isb[i] & isb[j]]
    same = int((sid[ch[:, 0]] & sid[ch[:, 1]]).any(axis=1).sum()) if len(ch) else 0
    return Parameterization(
        uv=uv,
        ends=ends,
        boundary=loop,
        solver=solver_used,
        weights=weights,
        flipped=count_flipped(uv, f),
        ends_method=ends_method,
        same_side_chords=same,
    )


def _dirichlet_system(
    w: np.ndarray, e: np.ndarray, isb: np.ndarray, inner: np.ndarray, uv: np.ndarray
) -> tuple[sp.csr_matrix, np.ndarray]:
    """Interior block ``A`` (SPD) and right-hand side of the harmonic system.

    ``A = diag(sum_j w_ij) - W[inner, inner]`` and ``rhs = W[inner, boundary] @ uv_boundary``.
    """
    n = len(isb)
    ni = len(inner)
    ii = np.full(n, -1, dtype=np.int64)
    ii[inner] = np.arange(ni)
    i, j = e[:, 0], e[:, 1]
    diag = np.bincount(i, weights=w, minlength=n) + np.bincount(j, weights=w, minlength=n)
    both = (ii[i] >= 0) & (ii[j] >= 0)
    ai, aj, aw = ii[i[both]], ii[j[both]], w[both]
    ar = np.arange(ni)
    A = sp.csr_matrix(
        (
            np.concatenate([-aw, -aw, diag[inner]]),
            (np.concatenate([ai, aj, ar]), np.concatenate([aj, ai, ar])),
        ),
        shape=(ni, ni),
    )
    A.sort_indices()
    if ni < 2**31 - 1 and A.nnz < 2**31 - 1:
        # int32 indices: scipy re-checks int64 index arrays on every product (about 1.5 ms
        # per matvec at 114k rows, more than the product itself)
        A.indices = A.indices.astype(np.int32)
        A.indptr = A.indptr.astype(np.int32)
    rhs = np.zeros((ni, 2))
    for a, b in ((i, j), (j, i)):  # inner end a, boundary end b
        m = (ii[a] >= 0) & isb[b]
        for c in range(2):
            rhs[:, c] += np.bincount(ii[a[m]], weights=w[m] * uv[b[m], c], minlength=ni)
    return A, rhs


def _solver_flips(uv: np.ndarray, f: np.ndarray, isb: np.ndarray) -> int:
    """Flipped / collapsed uv triangles with at least one interior vertex (those the
    solver decides; all-boundary triangles are fixed by the boundary map).
    """
    s = signed_areas(uv, f)
    sign = 1.0 if (s > 0).sum() >= (s < 0).sum() else -1.0
    free = ~(isb[f[:, 0]] & isb[f[:, 1]] & isb[f[:, 2]])
    return int(((s * sign <= 0) & free).sum())
