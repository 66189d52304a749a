"""Co-segmentation and fusion: optical crown + CT root -> one closed mesh per tooth (§3.5).

**Co-segmentation** (:func:`cosegment`): once the CT teeth are registered, an optical vertex
belongs to tooth k when it lies within ``tol_mm`` of k's CT surface along that surface's
normal, or inside it (the nearest tooth wins). Where an optical crown runs on past its CT
tooth (the gum beside it), the vertices are more than ``tol_mm`` outside every CT tooth and
stay gum: the CT tooth draws the crown-gum boundary, as in Jung et al.

**Fusion** (:func:`fuse_tooth`), "cut and zip", chosen over the paper's Delaunay region
growing and over a blended signed distance field because it keeps the optical crown's
vertices *and* faces exactly, never resamples the crown, and is closed and manifold by
construction:

1. the crown patch: the optical faces whose three vertices belong to the tooth, its largest
   piece, non-manifold boundary vertices shaved off; holes inside it (scanner holes, the
   contact with a neighbour) are closed by ear cutting in their plane, or by a fan to the
   CT surface (large holes) or to the hole's centre (a loop that ear cutting cannot close),
   the optical vertices do not move;
2. the root: the registered CT tooth mesh clipped (edges split, no resampling) by the surface
   that lies ``band_mm`` below the crown patch's border, measured along the tooth's axis
   as a function of the angle around it;
3. the transition band: the crown border and the root's cut border are joined by a strip of
   triangles, the two loops merged by angle around the axis (a zipper); the strip is
   ``band_mm`` wide and, because the two surfaces were registered to within a tenth of a
   millimetre, it continues both without a step; band faces that cross another face are
   untangled by edge flips (:func:`untangle_band`).

Every result is checked: closed, manifold, outward and free of self-intersections
(:func:`toothseg.ct.surface.mesh_checks` and :func:`~toothseg.ct.surface.self_intersections`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from toothseg.errors import ToothSegError
from toothseg.geometry.topology import half_edges


class FusionError(ToothSegError):
    """The crown and the root of one tooth cannot be joined."""

    code = "fusion-failed"


class CrownBorderError(FusionError):
    """The optical crown's border does not go once around the tooth's axis."""


class RootCutError(FusionError):
    """The CT tooth cut below the crown's border is not one tube around the axis.

    The cut runs through the furcation of a tooth with several roots.
    """


def cosegment(
    opt_v: np.ndarray,
    teeth: list[tuple[int, np.ndarray, np.ndarray]],
    opt_n: np.ndarray | None = None,
    tol_mm: float = 0.3,
    reach_mm: float = 1.5,
    min_cos: float = 0.3,
) -> np.ndarray:
    """FDI of each optical vertex from the registered CT teeth (0 = gum / not a tooth).

    Parameters
    ----------
    opt_v : (n, 3) float64 optical vertices.
    teeth : [(fdi, (k, 3) CT vertices in the optical frame, (k, 3) outward unit normals)].
    opt_n : (n, 3) optical unit normals; a vertex outside a CT tooth whose normal differs
        from the tooth's by more than ``arccos(min_cos)`` is gum (the gum's top beside a crown).
    tol_mm : how far outside a CT tooth a vertex may lie and still be that tooth.
    reach_mm : vertices farther than this from every CT vertex are gum.

    Returns
    -------
    (n,) int16
    """
    best = np.full(len(opt_v), np.inf)
    lab = np.zeros(len(opt_v), np.int16)
    for fdi, tv, tn in teeth:
        lo, hi = tv.min(0) - reach_mm, tv.max(0) + reach_mm
        cand = np.flatnonzero(np.all((opt_v >= lo) & (opt_v <= hi), axis=1))
        if cand.size == 0:
            continue
        d, j = cKDTree(tv).query(opt_v[cand], k=3, workers=1)
        # plane distance to the nearest CT vertices (mean of 3: smoother on a coarse mesh)
        pd = np.einsum("ikj,ikj->ik", opt_v[cand][:, None, :] - tv[j], tn[j]).mean(1)
        ok = (d[:, 0] < reach_mm) & (pd < tol_mm)
        if opt_n is not None:
            cos = np.einsum("ij,ij->i", opt_n[cand], tn[j[:, 0]])
            ok &= (cos > min_cos) | (pd < -0.05)
        score = np.abs(np.minimum(pd, 0.0)) * 0.1 + np.maximum(pd, 0.0)
        take = ok & (score < best[cand])
        best[cand[take]] = score[take]
        lab[cand[take]] = fdi
    return lab


def _compact(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    used = np.unique(f)
    remap = np.full(len(v), -1, np.int64)
    remap[used] = np.arange(len(used))
    return v[used], remap[f], used


def _largest_piece(f: np.ndarray, n: int) -> np.ndarray:
    """Boolean mask of the faces in the largest edge-connected piece."""
    import trimesh

    if len(f) == 0:
        return np.zeros(0, bool)
    adj = trimesh.graph.face_adjacency(f)
    comp = trimesh.graph.connected_component_labels(adj, node_count=len(f))
    result: np.ndarray = comp == np.bincount(comp).argmax()
    return result


def _boundary_edges(f: np.ndarray, n: int) -> np.ndarray:
    """(b, 2) directed half-edges with no twin (the boundary, in face order)."""
    he = half_edges(f)
    key = he[:, 0] * n + he[:, 1]
    rkey = he[:, 1] * n + he[:, 0]
    result: np.ndarray = he[~_isin(rkey, key)]
    return result


def _isin(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``np.isin(x, y)`` for int64 keys, by one sort of ``y`` and a binary search.

    About 3x faster than ``np.isin`` on the 10^4-10^5 half-edge keys of a crown.
    """
    if len(y) == 0:
        return np.zeros(len(x), bool)
    s = np.sort(y)
    p = np.searchsorted(s, x)
    p[p == len(s)] = 0
    result: np.ndarray = s[p] == x
    return result


def _cycle_order(verts: np.ndarray, nxt: np.ndarray) -> np.ndarray:
    """Vertices of one boundary cycle in successor order, by pointer jumping (list ranking)."""
    m = len(verts)
    pos = np.full(nxt.shape[0], -1, np.int64)
    pos[verts] = np.arange(m)
    succ = pos[nxt[verts]]
    if (succ < 0).any():
        raise FusionError("a boundary loop is not closed")
    # break the cycle before vertex 0: its predecessor becomes the end
    pred0 = int(np.flatnonzero(succ == 0)[0])
    succ = succ.copy()
    succ[pred0] = m  # terminal
    dist = np.where(succ == m, 0, 1).astype(np.int64)
    s = np.concatenate([succ, [m]])
    d = np.concatenate([dist, [0]])
    for _ in range(int(np.ceil(np.log2(max(m, 2)))) + 1):
        d = d + d[s]
        s = s[s]
    d = d[:m]
    return verts[np.argsort(-d, kind="stable")]


def boundary_loops_loose(f: np.ndarray, n: int) -> list[np.ndarray]:
    """Boundary loops as vertex sets (unordered), also where the border touches itself."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    b = _boundary_edges(f, n)
    if len(b) == 0:
        return []
    g = coo_matrix((np.ones(len(b)), (b[:, 0], b[:, 1])), shape=(n, n))
    _, comp = connected_components(g, directed=False)
    cb = comp[b[:, 0]]
    order = np.argsort(cb, kind="stable")
    return np.split(b[order, 0], np.flatnonzero(np.diff(cb[order])) + 1)


def boundary_loops(f: np.ndarray, n: int) -> list[np.ndarray]:
    """Ordered boundary loops (vertex ids, in the faces' half-edge direction)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    b = _boundary_edges(f, n)
    if len(b) == 0:
        return []
    if np.bincount(b[:, 0], minlength=n).max() > 1:
        raise FusionError("the boundary touches itself (a non-manifold vertex)")
    nxt = np.full(n, -1, np.int64)
    nxt[b[:, 0]] = b[:, 1]
    g = coo_matrix((np.ones(len(b)), (b[:, 0], b[:, 1])), shape=(n, n))
    _, comp = connected_components(g, directed=False)
    cb = comp[b[:, 0]]
    return [_cycle_order(b[cb == c, 0], nxt) for c in np.unique(cb)]


def crown_patch(
    opt_v: np.ndarray,
    opt_f: np.ndarray,
    lab: np.ndarray,
    fdi: int,
    axis_origin: np.ndarray | None = None,
    axis_dir: np.ndarray | None = None,
    hole_margin_mm: float = 0.3,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The optical faces of one tooth as a clean patch.

    Returns vertices (p, 3), faces (q, 3) and the original vertex ids (p,) of the patch:
    the largest piece of the faces whose three vertices carry ``fdi``, with the faces at
    non-manifold boundary vertices removed (a few passes). With the tooth's axis, the
    border is evened out first: faces below the highest border point of each 5° sector
    (taken over the sector and its neighbours) go, and every hole is widened by
    ``hole_margin_mm`` so that holes close together become one.
    """
    sel = (lab[opt_f] == fdi).all(1)
    if sel.sum() < 20:
        raise FusionError(f"tooth {fdi}: no optical crown under its CT tooth")
    v, f, used = _compact(opt_v, opt_f[sel])
    if axis_origin is not None and axis_dir is not None:
        f = f[_largest_piece(f, len(v))]
        a = axis_dir / np.linalg.norm(axis_dir)
        e1, e2 = _frame(a)
        rel = v - axis_origin
        th = np.arctan2(rel @ e2, rel @ e1)
        h = rel @ a
        loops = boundary_loops_loose(f, len(v))
        if loops:
            # a loop goes around the axis when its vertices fill at least 33 of 36 sectors
            winds = [
                np.unique(((th[lp] + np.pi) / (2 * np.pi) * 36).astype(int) % 36).size >= 33
                for lp in loops
            ]
            hl = [h[lp].mean() if w else np.inf for lp, w in zip(loops, winds, strict=True)]
            k = int(np.argmin(hl))
            if np.isfinite(hl[k]):
                outer = loops[k]
                nb = 72
                bins = ((th[outer] + np.pi) / (2 * np.pi) * nb).astype(int) % nb
                hb = np.full(nb, -np.inf)
                np.maximum.at(hb, bins, h[outer])
                have = np.isfinite(hb)
                idx = np.arange(nb)
                hb = np.interp(idx, idx[have], hb[have], period=nb)
                hb = np.maximum(np.maximum(hb, np.roll(hb, 1)), np.roll(hb, -1))
                pos = (th + np.pi) / (2 * np.pi) * nb
                level = np.interp(pos, np.arange(nb + 1), np.concatenate([hb, hb[:1]]))
                f = f[(h[f] > level[f]).all(1)]
                holes = [lp for i, lp in enumerate(loops) if i != k]
                if holes and hole_margin_mm > 0:
                    hv = np.concatenate(holes)
                    d, _ = cKDTree(v[hv]).query(v, distance_upper_bound=hole_margin_mm)
                    f = f[~(d[f] < hole_margin_mm).any(1)]
        v, f, used2 = _compact(v, f)
        used = used[used2]
    for _ in range(20):
        f = f[_largest_piece(f, len(v))]
        b = _boundary_edges(f, len(v))
        # vertices where the border touches itself, and ears (faces with two border edges)
        bad = np.flatnonzero(np.bincount(b[:, 0], minlength=len(v)) > 1)
        he = half_edges(f)
        bkey = b[:, 0] * len(v) + b[:, 1]
        ears = np.isin(he[:, 0] * len(v) + he[:, 1], bkey).reshape(-1, 3).sum(1) >= 2
        if bad.size == 0 and not ears.any():
            break
        f = f[~np.isin(f, bad).any(1) & ~ears]
    v2, f2, used2 = _compact(v, f)
    return v2, f2, used[used2]


def clip_below(v: np.ndarray, f: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The part of a mesh where the vertex scalar ``g`` < 0, edges split at g = 0 (linear).

    Returns vertices (original ones first, then the new cut vertices) and faces,
    orientation kept; unused vertices are removed.
    """
    g = np.where(np.abs(g) < 1e-5, 1e-5, g)
    neg = g[f] < 0
    cnt = neg.sum(1)
    keep = f[cnt == 3]
    mixed = (cnt == 1) | (cnt == 2)
    fm, nm, cm = f[mixed], neg[mixed], cnt[mixed]
    # the odd vertex: the negative one when one is negative, the positive one when two are
    odd = np.where(cm == 1, np.argmax(nm, 1), np.argmin(nm, 1))
    roll = (np.arange(3)[None, :] + odd[:, None]) % 3
    fr = np.take_along_axis(fm, roll, 1)
    o, p, q = fr[:, 0], fr[:, 1], fr[:, 2]
    n = len(v)
    ea = np.concatenate([np.stack([o, p], 1), np.stack([o, q], 1)])
    key = np.minimum(ea[:, 0], ea[:, 1]) * n + np.maximum(ea[:, 0], ea[:, 1])
    uk, inv = np.unique(key, return_inverse=True)
    a, b = uk // n, uk % n
    t = g[a] / (g[a] - g[b])
    newv = v[a] + t[:, None] * (v[b] - v[a])
    ids = n + inv
    x_op, x_oq = ids[: len(o)], ids[len(o) :]
    one = cm == 1
    tris = [
        keep,
        np.stack([o[one], x_op[one], x_oq[one]], 1),
        np.stack([x_op[~one], p[~one], q[~one]], 1),
        np.stack([x_op[~one], q[~one], x_oq[~one]], 1),
    ]
    fo = np.concatenate(tris)
    vo = np.concatenate([v, newv])
    vo, fo, _ = _compact(vo, fo)
    return vo, fo


@dataclass
class FusedTooth:
    """One fused tooth in the optical frame."""

    fdi: int
    vertices: np.ndarray  # (n, 3) float64: the crown's optical vertices first, unchanged
    faces: np.ndarray  # (m, 3) int64, outward
    n_crown: int  # vertices[:n_crown] are optical vertices
    crown_ids: np.ndarray  # (n_crown,) their ids in the optical scan
    checks: dict[str, Any]
    parts: dict[str, int] = field(
        default_factory=dict
    )  # face counts: crown, holes, band, root (in order)


def _frame(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = axis / np.linalg.norm(axis)
    e1 = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(a, e1)


def _cap(v: np.ndarray, loop: np.ndarray) -> np.ndarray:
    """Faces closing one hole loop (given in the patch's half-edge order), by ear cutting
    in the loop's best-fit plane; the faces run against the loop, as a patch's faces must.
    """
    import mapbox_earcut

    p = v[loop]
    c = p.mean(0)
    _, _, vt = np.linalg.svd(p - c, full_matrices=False)
    uv = (p - c) @ vt[:2].T
    tri = np.asarray(
        mapbox_earcut.triangulate_float64(uv, np.array([len(loop)], np.uint32)), np.int64
    ).reshape(-1, 3)
    if len(tri) == 0:
        raise FusionError("a hole in the optical crown cannot be closed")
    return _orient_against(loop[tri], loop)


def _closes(cap: np.ndarray, loop: np.ndarray, crown_keys: np.ndarray, n: int) -> bool:
    """Whether ``cap`` (faces on the loop's vertices) closes the hole ``loop`` of a patch
    whose sorted half-edge keys (``tail * n + head``) are ``crown_keys``: its border is the
    loop reversed, and none of its half-edges or inner edges is already in the patch.
    """
    he = half_edges(cap)
    key = he[:, 0] * n + he[:, 1]
    rkey = he[:, 1] * n + he[:, 0]
    if np.unique(key).size != key.size:
        return False
    pos = np.clip(np.searchsorted(crown_keys, np.concatenate([key, rkey])), 0, len(crown_keys) - 1)
    in_crown = crown_keys[pos] == np.concatenate([key, rkey])
    inner = np.isin(key, rkey)
    # a cap half-edge may only meet the patch as the twin of a border half-edge
    if in_crown[: len(key)].any() or (in_crown[len(key) :] & inner).any():
        return False
    want = np.sort(np.roll(loop, -1) * n + loop)
    return bool(np.array_equal(np.sort(key[~inner]), want))


def _orient_against(faces: np.ndarray, loop: np.ndarray) -> np.ndarray:
    """Flip ``faces`` as a whole so that they hold the loop's edges reversed (b -> a for each
    loop edge a -> b), which joins them consistently to the patch the loop bounds.
    """
    n = int(max(faces.max(), loop.max())) + 1
    he = half_edges(faces)
    key = he[:, 0] * n + he[:, 1]
    fwd = np.stack([loop, np.roll(loop, -1)], 1)
    same = np.isin(fwd[:, 0] * n + fwd[:, 1], key).sum()
    rev = np.isin(fwd[:, 1] * n + fwd[:, 0], key).sum()
    return faces[:, ::-1] if same > rev else faces


def _band(
    crown_v: np.ndarray,
    lp: np.ndarray,
    rv: np.ndarray,
    rl: np.ndarray,
    origin: np.ndarray,
    a: np.ndarray,
    e1: np.ndarray,
    e2: np.ndarray,
) -> np.ndarray:
    """Triangles of the transition band between the crown border ``lp`` and the root's cut
    border ``rl``, in local indices (crown border 0..len(lp)-1, then the root border).

    Both loops are laid out in a plane in polar coordinates (angle around the axis, radius
    growing with the height along the axis): the crown border is the outer ring, the root's
    border the hole, and ear cutting triangulates the ring between them without folds.
    """
    import mapbox_earcut

    pa, pb = crown_v[lp] - origin, rv[rl] - origin
    ha, hb = pa @ a, pb @ a
    r0 = float(np.linalg.norm(pa - ha[:, None] * a, axis=1).mean())
    low = min(ha.min(), hb.min())

    def polar(p: np.ndarray, h: np.ndarray) -> np.ndarray:
        th = np.arctan2(p @ e2, p @ e1)
        rho = r0 + (h - low)
        return np.stack([rho * np.cos(th), rho * np.sin(th)], 1)

    uv = np.concatenate([polar(pa, ha), polar(pb, hb)])
    rings = np.array([len(lp), len(lp) + len(rl)], np.uint32)
    tri = np.asarray(mapbox_earcut.triangulate_float64(uv, rings), np.int64).reshape(-1, 3)
    if len(tri) != len(lp) + len(rl):  # a point fell on another: nudge the layout once
        jit = np.random.default_rng(len(uv)).normal(0.0, 1e-4, uv.shape)
        tri = np.asarray(mapbox_earcut.triangulate_float64(uv + jit, rings), np.int64).reshape(
            -1, 3
        )
    if len(tri) != len(lp) + len(rl):
        # the border is not a simple curve in the layout: merge the two loops by angle instead
        tri = _zipper(uv[: len(lp)], uv[len(lp) :], len(lp))
    ids = np.concatenate(
        [lp, len(crown_v) + rl]
    )  # temporary global ids to orient against the crown
    glob = ids[tri]
    glob = _orient_against(glob, lp)
    flip = not np.array_equal(glob[:, 0], ids[tri][:, 0]) or not np.array_equal(
        glob[:, 1], ids[tri][:, 1]
    )
    return tri[:, ::-1] if flip else tri


def _zipper(ua: np.ndarray, ub: np.ndarray, n_a: int) -> np.ndarray:
    """Band between two loops laid out around the origin (``ua`` outer, ``ub`` inner), merged
    by their (monotone) angles: each step advances the loop whose next vertex comes first.
    Local indices as :func:`_band`; orientation fixed by the caller's check.
    """
    ta = np.arctan2(ua[:, 1], ua[:, 0])
    tb = np.arctan2(ub[:, 1], ub[:, 0])
    sa = np.sign(_turn_angles(ta)) or 1.0
    ta, tb = sa * ta, sa * tb
    sb = np.sign(_turn_angles(tb)) or 1.0
    order_b = np.arange(len(tb)) if sb > 0 else np.arange(len(tb))[::-1]
    tb = tb[order_b]
    phi0 = ta[0]
    pa = np.maximum.accumulate(_unwrap(ta) - phi0)
    start = int(np.argmin((tb - phi0) % (2 * np.pi)))
    order_b = np.roll(order_b, -start)
    tb = np.roll(tb, -start)
    tb0 = (tb[0] - phi0) % (2 * np.pi)
    pb = np.maximum.accumulate(tb0 + _unwrap(tb) - tb[0])
    n_b = len(tb)
    ev_t = np.concatenate([np.append(pa[1:], 2 * np.pi), np.append(pb[1:], 2 * np.pi + tb0)])
    ev_a = np.concatenate([np.ones(n_a, bool), np.zeros(n_b, bool)])
    o = np.lexsort((~ev_a, ev_t))
    ev_a = ev_a[o]
    i = np.concatenate([[0], np.cumsum(ev_a)[:-1]])
    j = np.concatenate([[0], np.cumsum(~ev_a)[:-1]])
    ai, ai1 = i % n_a, (i + 1) % n_a
    bj, bj1 = n_a + order_b[j % n_b], n_a + order_b[(j + 1) % n_b]
    return np.where(ev_a[:, None], np.stack([ai1, ai, bj], 1), np.stack([ai, bj, bj1], 1))


def _unwrap(theta: np.ndarray) -> np.ndarray:
    d = (np.diff(theta) + np.pi) % (2 * np.pi) - np.pi
    return np.concatenate([[theta[0]], theta[0] + np.cumsum(d)])


def _turn_angles(theta: np.ndarray) -> float:
    d = np.diff(np.append(theta, theta[0]))
    return float(((d + np.pi) % (2 * np.pi) - np.pi).sum())


def _turn(rel: np.ndarray, e1: np.ndarray, e2: np.ndarray) -> float:
    """Total angle (rad) a closed loop of points ``rel`` (relative to the axis) turns about it."""
    th = np.arctan2(rel @ e2, rel @ e1)
    d = np.diff(np.append(th, th[0]))
    return float(((d + np.pi) % (2 * np.pi) - np.pi).sum())


def fuse_tooth(
    fdi: int,
    crown_v: np.ndarray,
    crown_f: np.ndarray,
    crown_ids: np.ndarray,
    root_v: np.ndarray,
    root_f: np.ndarray,
    axis_origin: np.ndarray,
    axis_dir: np.ndarray,
    band_mm: float = 0.8,
    check: bool = True,
) -> FusedTooth:
    """Join an optical crown patch and a registered CT tooth into one closed mesh.

    Parameters
    ----------
    crown_v, crown_f : the crown patch (optical frame), from :func:`crown_patch`.
    crown_ids : (p,) the patch vertices' ids in the optical scan.
    root_v, root_f : the whole CT tooth, closed, outward, in the optical frame.
    axis_origin, axis_dir : (3,) the tooth's crown-root junction and long axis (apex -> crown).
    band_mm : width of the transition band below the crown's border.

    Returns
    -------
    FusedTooth

    Raises
    ------
    CrownBorderError
        The crown's border does not go once around the axis.
    RootCutError
        The cut root has no single border around the axis.
    FusionError
        Any other reason the two cannot be joined.
    """
    from toothseg.ct.surface import crossing_pairs, mesh_checks, self_intersections

    a = axis_dir / np.linalg.norm(axis_dir)
    e1, e2 = _frame(a)
    nc = len(crown_v)
    loops = boundary_loops(crown_f, nc)
    if not loops:
        raise FusionError(f"tooth {fdi}: the optical crown has no border")
    # the outer border is the loop that winds once around the axis (lowest if several);
    # the others are holes: scanner holes and the contacts with the neighbours
    winds = np.array([abs(_turn(crown_v[lp] - axis_origin, e1, e2)) > np.pi for lp in loops])
    if not winds.any():
        raise CrownBorderError(
            f"tooth {fdi}: the crown's border does not go around the tooth's axis once"
        )
    h_loop = np.array([float(((crown_v[lp] - axis_origin) @ a).mean()) for lp in loops])
    outer = int(np.argmin(np.where(winds, h_loop, np.inf)))
    extra_v: list[np.ndarray] = []
    extra_f: list[np.ndarray] = []
    n_extra = 0
    ct_tree = cKDTree(root_v)
    crown_t = crown_v[crown_f]
    crown_c, crown_lo, crown_hi = crown_t.mean(1), crown_t.min(1), crown_t.max(1)
    crown_tree = cKDTree(crown_c)
    he = half_edges(crown_f)
    crown_keys = np.sort(he[:, 0] * nc + he[:, 1])
    for k, hole in enumerate(loops):
        if k == outer:
            continue
        c = crown_v[hole].mean(0)
        fan = np.stack([np.roll(hole, -1), hole, np.full(len(hole), -1)], 1)
        cap = _cap(crown_v, hole)
        # (faces with -1 for the new vertex, the new vertex or None)
        options: list[tuple[np.ndarray, np.ndarray | None]] = []
        if _closes(cap, hole, crown_keys, nc):
            options.append((cap, None))
        else:
            # the loop is not a simple polygon in its plane and ear cutting left it open:
            # a fan to its centre closes any loop
            options.append((fan, c))
        if len(hole) >= 20:
            # a large hole may be curved: a fan to the CT surface below its centre instead,
            # when that crosses the crown less often than the flat cap
            options.append((fan, root_v[ct_tree.query(c)[1]]))
        if len(options) > 1:
            r_hole = float(np.linalg.norm(crown_v[hole] - c, axis=1).max())
            near = np.sort(np.asarray(crown_tree.query_ball_point(c, r_hole + 1.0), np.int64))
            counts = []
            nlo, nhi = crown_lo[near], crown_hi[near]
            for fo, apex in options:
                vv = crown_v if apex is None else np.concatenate([crown_v, apex[None]])
                fl = np.where(fo < 0, nc, fo)
                # the new faces against the crown near the hole and against each other
                # (the crown's own faces are the scan's and are not tested here)
                tl = vv[fl]
                flo, fhi = tl.min(1), tl.max(1)
                ov = np.all((flo[:, None] <= nhi[None]) & (nlo[None] <= fhi[:, None]), axis=2)
                ia, ib = np.nonzero(ov)
                ca, cb = np.triu_indices(len(fl), 1)
                allf = np.concatenate([crown_f[near], fl])
                k0 = len(near)
                cand = np.concatenate([np.stack([k0 + ia, ib], 1), np.stack([k0 + ca, k0 + cb], 1)])
                counts.append(len(crossing_pairs(vv, allf, cand)))
            choice = options[int(np.argmin(counts))]  # the first of equals: the cap
        else:
            choice = options[0]
        cap, apex = choice
        if apex is not None:
            extra_v.append(apex[None])
            cap = np.where(cap < 0, nc + n_extra, cap)
            n_extra += 1
        extra_f.append(cap)
    lp = loops[outer]
    rel = crown_v[lp] - axis_origin
    th = np.arctan2(rel @ e2, rel @ e1)
    turn = _turn(rel, e1, e2)
    if turn < 0:  # make the crown border run with increasing angle
        e2 = -e2
        th = -th
    h = rel @ a
    # the cut below the border: lowest border height per 5° bin, circularly smoothed
    nb = 72
    bins = ((th + np.pi) / (2 * np.pi) * nb).astype(int) % nb
    hb = np.full(nb, np.inf)
    np.minimum.at(hb, bins, h)
    have = np.isfinite(hb)
    idx = np.arange(nb)
    hb = np.interp(idx, idx[have], hb[have], period=nb)
    hb = np.minimum(hb, (np.roll(hb, 1) + hb + np.roll(hb, -1)) / 3.0)
    hb = np.minimum(np.minimum(hb, np.roll(hb, 1)), np.roll(hb, -1))
    rrel = root_v - axis_origin
    rth = np.arctan2(rrel @ e2, rrel @ e1)
    rpos = (rth + np.pi) / (2 * np.pi) * nb
    cut = np.interp(rpos, np.arange(nb + 1), np.concatenate([hb, hb[:1]])) - band_mm
    g = rrel @ a - cut
    rv, rf = clip_below(root_v, root_f, g)
    rf = rf[_largest_piece(rf, len(rv))]
    rv, rf, _ = _compact(rv, rf)
    rloops = boundary_loops(rf, len(rv))
    if len(rloops) != 1:
        raise RootCutError(f"tooth {fdi}: the cut root has {len(rloops)} borders, not one")
    rl = rloops[0][::-1]  # the root's border runs the other way; reverse it to increasing angle
    if abs(abs(_turn(rv[rl] - axis_origin, e1, e2)) - 2 * np.pi) > 0.5:
        raise RootCutError(f"tooth {fdi}: the root's cut border does not go around the axis once")
    band = _band(crown_v, lp, rv, rl, axis_origin, a, e1, e2)
    base_r = nc + n_extra
    band = np.where(
        band >= len(lp),
        base_r + rl[np.clip(band - len(lp), 0, len(rl) - 1)],
        lp[np.clip(band, 0, len(lp) - 1)],
    )
    verts = np.concatenate([crown_v] + extra_v + [rv])
    faces = np.concatenate([crown_f] + extra_f + [band, rf + base_r]).astype(np.int64)
    checks: dict[str, Any] = {}
    if check:
        checks = dict(mesh_checks(verts, faces))
        checks["self_intersections"] = self_intersections(verts, faces)
    parts = {
        "crown": len(crown_f),
        "holes": int(sum(len(x) for x in extra_f)),
        "band": len(band),
        "root": len(rf),
    }
    return FusedTooth(fdi, verts, faces, nc, crown_ids, checks, parts)


def untangle_band(
    ft: FusedTooth, pairs: np.ndarray, rounds: int = 4
) -> tuple[FusedTooth, np.ndarray]:
    """Flip edges of the transition band to remove crossing face pairs.

    A band face in a crossing pair and its band neighbour across one of its edges form a
    quadrilateral; the shared edge is flipped to the other diagonal when that lowers the
    number of crossings of the two faces with every other face, the new diagonal is not an
    edge yet and both new faces keep facing the way the two old ones did. Only the band's
    faces change: the crown's and the root's vertices and faces stay as they are.

    Parameters
    ----------
    ft : a fused tooth from :func:`fuse_tooth` (``parts`` gives the band's face range).
    pairs : (p, 2) crossing face pairs of ``ft`` (all those that involve a band face).
    rounds : passes over the band faces still crossing.

    Returns
    -------
    The tooth with the new band faces (a copy) and its crossing pairs: ``pairs`` updated
    for every flip.
    """
    from toothseg.ct.surface import crossing_pairs
    from toothseg.geometry.topology import face_normals

    v = ft.vertices
    f = ft.faces.copy()
    b0 = ft.parts["crown"] + ft.parts["holes"]
    band = np.arange(b0, b0 + ft.parts["band"])
    # faces that can hold an edge between two band vertices
    touch = np.flatnonzero(np.isin(f, np.unique(f[band])).any(1))
    tri = v[f]
    flo, fhi = tri.min(1), tri.max(1)
    # broad phase: two triangles that cross have overlapping bounding balls. The faces
    # outside the band never change: a k-d tree of their centres finds those within
    # reach; the band's faces (flipped here) and the few largest faces are tested directly
    cen = tri.mean(1)
    rad = np.sqrt(((tri - cen[:, None, :]) ** 2).sum(2).max(1))
    fixed = np.ones(len(f), bool)
    fixed[band] = False
    reach = float(np.percentile(rad[fixed], 99.5)) if fixed.any() else 0.0
    in_tree = np.flatnonzero(fixed & (rad <= reach))
    direct = np.flatnonzero(~fixed | (rad > reach))
    tree = cKDTree(cen[in_tree]) if len(in_tree) else None

    def hits(sel: np.ndarray) -> np.ndarray:
        """Crossing pairs of the faces ``sel`` with every face."""
        cand = []
        for s in sel:
            t = v[f[s]]
            c_s = t.mean(0)
            r_s = float(np.sqrt(((t - c_s) ** 2).sum(1).max()))
            near = in_tree[tree.query_ball_point(c_s, r_s + reach)] if tree is not None else []
            idx = np.concatenate([np.asarray(near, np.int64), direct])
            box = np.all((flo[idx] <= fhi[s]) & (fhi[idx] >= flo[s]), axis=1)
            cand.append(np.sort(idx[box]))
        a = np.concatenate([np.full(len(c), s) for s, c in zip(sel, cand, strict=True)])
        b = np.concatenate(cand)
        ok = (a != b) & ~(np.isin(b, sel) & (b < a))  # the pair of the two once
        return crossing_pairs(v, f, np.stack([a[ok], b[ok]], 1))

    cur = np.asarray(pairs, np.int64).reshape(-1, 2)
    for _ in range(rounds):
        changed = False
        bad = np.unique(cur.ravel())
        for fi in bad[(bad >= band[0]) & (bad <= band[-1])] if len(band) else []:
            if not (cur == fi).any():
                continue  # an earlier flip cleared it
            for e in range(3):
                a, b, c = f[fi, e], f[fi, (e + 1) % 3], f[fi, (e + 2) % 3]
                fb = f[band]
                # the band neighbour across a -> b holds b -> a
                gi = band[
                    ((fb[:, 0] == b) & (fb[:, 1] == a))
                    | ((fb[:, 1] == b) & (fb[:, 2] == a))
                    | ((fb[:, 2] == b) & (fb[:, 0] == a))
                ]
                if len(gi) != 1:
                    continue
                gj = int(gi[0])
                d = int(np.setdiff1d(f[gj], [a, b])[0])
                ft_ = f[touch]
                if d == c or ((ft_ == c).any(1) & (ft_ == d).any(1)).any():
                    continue
                old = f[[fi, gj]].copy()
                new = np.array([[a, d, c], [b, c, d]])
                n_new = face_normals(v, new, unit=False)
                if (np.linalg.norm(n_new, axis=1) < 1e-12).any() or (
                    n_new @ face_normals(v, old).sum(0) <= 0
                ).any():
                    continue
                sel = np.array([fi, gj])
                before = int(np.isin(cur, sel).any(1).sum())
                f[sel] = new
                flo[sel], fhi[sel] = v[new].min(1), v[new].max(1)
                after = hits(sel)
                if len(after) < before:
                    cur = np.concatenate([cur[~np.isin(cur, sel).any(1)], after])
                    changed = True
                    break
                f[sel] = old
                flo[sel], fhi[sel] = v[old].min(1), v[old].max(1)
        if not changed or len(cur) == 0:
            break
    out = FusedTooth(ft.fdi, v, f, ft.n_crown, ft.crown_ids, ft.checks, dict(ft.parts))
    return out, cur
