"""Trim a repaired scan to the dental arch (palate, tongue flaps, deep gum).

Why: on an untrimmed upper jaw the farthest geodesic boundary pair (paper 000,
Eq. 2) can land on the palate rim and the teeth then fold into a U inside the
rectangle.  Keeping a band of gum around the crowns makes the boundary run
around the arch, so the two arch ends are the distal ends of the last teeth.

Method (:func:`trim_to_arch`)
-----------------------------
1. Occlusal axis ``z`` (:func:`occlusal_axis`), height ``h = x . z``.
2. Local cusp envelope: the scan is cut into angular sectors around the
   centroid of its highest points (seen along ``z``); the envelope of a sector
   is the highest point of it and its two neighbours, but never lower than
   ``global top - envelope_drop_mm`` (sectors without teeth, e.g. the posterior
   palate rim, do not define a low envelope).  This follows occlusal planes
   that are tilted, curved (curve of Spee) or not exactly along ``z``.
3. Crown seeds: vertices within ``seed_mm`` below their sector envelope.
4. Keep vertices within ``geodesic_mm`` of the seeds (Dijkstra over the edge
   graph) and at most ``band_mm`` below their envelope.  The palate vault and
   the tongue / floor of the mouth are far from every crown along the surface;
   deep buccal gum is far below the envelope.
5. Topological clean-up so that the result is again one disk (chi = 1, one
   boundary loop): removed regions that do not reach the original boundary
   (they would be holes) are put back, only the largest edge-connected part is
   kept, removed faces around pinch vertices are put back, and every chord
   (interior edge joining two boundary vertices) cuts off its smaller side when
   that side is small (ears, flaps).  If clean-up does not reach a disk the
   input is returned unchanged with a ``trim_skipped`` repair step.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy import ndimage
from scipy.sparse import csgraph
from scipy.spatial import cKDTree

from toothseg.errors import InvalidMeshError
from toothseg.geometry.curvature import _check, boundary_vertex_mask, sorted_unique
from toothseg.geometry.topology import EdgeTopology, edge_topology, face_areas, face_normals
from toothseg.types import RepairStep, WorkMesh

__all__ = ["occlusal_axis", "trim_to_arch", "arch_keep_mask", "is_disk"]


def _vertex_areas(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    fa = face_areas(v, f)
    return np.bincount(f.ravel(), weights=np.repeat(fa / 3.0, 3), minlength=len(v))


def occlusal_axis(
    vertices: np.ndarray, faces: np.ndarray, boundary_mask: np.ndarray | None = None
) -> np.ndarray:
    """Unit vector from the gum / base of the scan toward the cusp tips.

    The axis is the smallest-variance principal direction of the
    area-weighted vertices (an arch is wide and deep but shallow).  Its sign
    is chosen so that the open boundary (which runs along the gum base) lies
    "below" the area centroid; for a closed surface, or when the boundary
    test is inconclusive, the area-weighted mean face normal decides.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    boundary_mask : (n,) bool, optional
        Boundary vertices of ``faces``, when the caller has them already.

    Returns
    -------
    z : (3,) float64, unit length
    """
    v, f = _check(vertices, faces)
    w = _vertex_areas(v, f)
    if w.sum() <= 0:
        raise InvalidMeshError("all faces have zero area")
    c = (v * w[:, None]).sum(0) / w.sum()
    p = v - c
    cov = (p * w[:, None]).T @ p / w.sum()
    _, vec = np.linalg.eigh(cov)
    z = vec[:, 0].copy()
    bnd = (
        boundary_vertex_mask(f, len(v))
        if boundary_mask is None
        else np.asarray(boundary_mask, dtype=bool)
    )
    score = 0.0
    if bnd.any():
        score = float(np.dot(c - v[bnd].mean(0), z))
        spread = float(np.sqrt(max(float(z @ cov @ z), 1e-30)))
        if abs(score) < 0.05 * spread:
            score = 0.0
    if score == 0.0:
        score = float(face_normals(v, f, unit=False).sum(0) @ z)
    if score < 0:
        z = -z
    result: np.ndarray = z / np.linalg.norm(z)
    return result


def _plane_basis(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    tmp = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(z, tmp)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(z, e1)


def _edges(f: np.ndarray) -> np.ndarray:
    return edge_topology(f, int(f.max()) + 1).edges


def arch_keep_mask(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    n_sectors: int = 24,
    seed_mm: float = 4.0,
    geodesic_mm: float = 12.0,
    band_mm: float = 16.0,
    envelope_drop_mm: float = 4.5,
    local_mm: float = 6.0,
    seed_far_mm: float = 7.0,
    seed_reach_mm: float = 12.0,
    palate_mm: float = 9.0,
    neighbour_max: bool = False,
    topology: EdgeTopology | None = None,
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Vertices to keep (before topological clean-up) and diagnostics.

    ``topology`` is :func:`toothseg.geometry.curvature.edge_topology` of ``faces`` when the
    caller has it already.

    Returns
    -------
    keep : (n,) bool
    info : dict
        ``height`` (n,), ``envelope`` (n,), ``depth`` (n,) = envelope - height,
        ``geodesic`` (n,) distance to the crown seeds in mm, ``seeds`` (n,) bool,
        ``lingual`` (n,) bool (closer to the arch centre than the crowns of its
        sector), ``axis`` (3,).
    """
    v, f = _check(vertices, faces)
    n = len(v)
    topo = edge_topology(f, n) if topology is None else topology
    z = occlusal_axis(v, f, boundary_mask=topo.boundary_vertices(n))
    h = v @ z
    e1, e2 = _plane_basis(z)
    p = np.stack([v @ e1, v @ e2], axis=1)
    used = np.zeros(n, dtype=bool)
    used[f.ravel()] = True
    top = float(np.percentile(h[used], 99.5))
    area = _vertex_areas(v, f)
    centre = (p * area[:, None]).sum(0) / area.sum()
    for _ in range(2):  # sectors around the area centroid, then around the crowns' centroid
        d = p - centre
        ang = np.arctan2(d[:, 1], d[:, 0])
        sec = np.minimum(((ang + np.pi) / (2 * np.pi) * n_sectors).astype(np.int64), n_sectors - 1)
        smax = np.full(n_sectors, -np.inf)
        np.maximum.at(smax, sec[used], h[used])
        env_s = np.maximum(np.maximum(smax, np.roll(smax, 1)), np.roll(smax, -1))
        env_s = np.clip(env_s, top - envelope_drop_mm, top + 1.0)
        crowns = used & (h >= env_s[sec] - seed_mm)
        centre = p[crowns].mean(0)
    d = p - centre
    ang = np.arctan2(d[:, 1], d[:, 0])
    sec = np.minimum(((ang + np.pi) / (2 * np.pi) * n_sectors).astype(np.int64), n_sectors - 1)
    smax = np.full(n_sectors, -np.inf)
    np.maximum.at(smax, sec[used], h[used])
    env_s = (
        smax
        if not neighbour_max
        else np.maximum(np.maximum(smax, np.roll(smax, 1)), np.roll(smax, -1))
    )
    env_s = np.minimum(env_s, top + 1.0)  # stray spikes above the robust top do not count
    env_s = np.maximum(env_s, top - envelope_drop_mm)
    env = env_s[sec]
    depth = env - h
    # local envelope: highest point within local_mm in the occlusal projection
    # (a 1 mm grid and a disk-shaped maximum filter), so that teeth lower than
    # the sector envelope (tilted molars, curve of Spee) still have seeds
    cell = 1.0
    ij = np.floor((p - p[used].min(0)) / cell).astype(np.int64)
    ij = np.clip(ij, 0, None)
    shp = tuple(int(x) for x in ij[used].max(0) + 1)
    grid = np.full(shp, -np.inf)
    np.maximum.at(grid, (ij[used, 0], ij[used, 1]), h[used])
    rad = int(np.ceil(local_mm / cell))
    yy, xx = np.mgrid[-rad : rad + 1, -rad : rad + 1]
    grid_max = ndimage.maximum_filter(
        grid, footprint=(xx**2 + yy**2) <= rad * rad, mode="constant", cval=-np.inf
    )
    local_env = grid_max[np.minimum(ij[:, 0], shp[0] - 1), np.minimum(ij[:, 1], shp[1] - 1)]
    strong = used & (depth <= seed_mm)
    # ring radius of the crowns per sector (distance from the arch centre); the
    # region well inside the ring is palate / tongue
    r = np.linalg.norm(d, axis=1)
    rs = np.full(n_sectors, np.nan)
    for s in range(n_sectors):  # loop over sectors, not vertices
        m = strong & (sec == s)
        if m.sum() >= 3:
            rs[s] = np.median(r[m])
    ok = np.isfinite(rs)
    if ok.any() and not ok.all():  # sectors without crowns take the nearest crown sector's ring
        idx = np.flatnonzero(ok)
        k = np.arange(n_sectors)
        dist = np.abs(k[:, None] - idx[None, :])
        dist = np.minimum(dist, n_sectors - dist)
        rs = rs[idx[np.argmin(dist, axis=1)]]
    ring = rs[sec]
    palatal = np.isfinite(ring) & (r < ring - palate_mm)
    lingual = np.isfinite(ring) & (r < ring)
    weak = used & (local_env - h <= seed_mm) & (depth <= seed_far_mm) & ~palatal
    if strong.any() and weak.any():
        near, _ = cKDTree(p[strong]).query(p[weak], distance_upper_bound=seed_reach_mm)
        w_ids = np.flatnonzero(weak)
        weak[w_ids[~np.isfinite(near)]] = False
    seeds = strong | weak
    e = topo.edges
    dv = v[e[:, 0]] - v[e[:, 1]]
    w = np.maximum(np.sqrt(np.einsum("ij,ij->i", dv, dv)), 1e-12)
    w2 = np.concatenate([w, w])
    g = sp.csr_matrix(
        (w2, (np.concatenate([e[:, 0], e[:, 1]]), np.concatenate([e[:, 1], e[:, 0]]))), shape=(n, n)
    )
    src = np.flatnonzero(seeds)
    geo = csgraph.dijkstra(g, indices=src, min_only=True)
    keep = used & (geo <= geodesic_mm) & (depth <= band_mm)
    info = {
        "height": h,
        "envelope": env,
        "depth": depth,
        "geodesic": geo,
        "seeds": seeds,
        "lingual": lingual,
        "axis": z,
    }
    return keep, info


# ----------------------------------------------------------------------- topology


def _components(mask: np.ndarray, fa: np.ndarray, fb: np.ndarray) -> tuple[int, np.ndarray]:
    m = len(mask)
    ok = mask[fa] & mask[fb]
    g = sp.coo_matrix((np.ones(ok.sum()), (fa[ok], fb[ok])), shape=(m, m))
    k, lab = csgraph.connected_components(g, directed=False)
    lab = np.where(mask, lab, -1)
    return k, lab


def _boundary_stats(
    f: np.ndarray, n: int, topology: EdgeTopology | None = None
) -> tuple[int, int, int]:
    """(euler characteristic, boundary loops, non-manifold boundary vertices) of faces f."""
    if len(f) == 0:
        return 0, 0, 0
    topo = edge_topology(f, n) if topology is None else topology
    n_used = len(sorted_unique(f))
    chi = n_used - len(topo.edges) + len(f)
    be = topo.edges[topo.count == 1]
    bv = be.ravel()
    deg = np.bincount(bv, minlength=n)
    pinch = int((deg > 2).sum())
    if len(be) == 0:
        return chi, 0, pinch
    g = sp.coo_matrix((np.ones(len(be)), (be[:, 0], be[:, 1])), shape=(n, n))
    k, lab = csgraph.connected_components(g, directed=False)
    loops = len(sorted_unique(lab[bv]))
    return chi, loops, pinch


def is_disk(faces: np.ndarray, n_vertices: int, topology: EdgeTopology | None = None) -> bool:
    """True when the faces form one manifold disk: chi = 1, one boundary loop, no pinches,
    every edge used by at most two faces.  ``topology``: :func:`edge_topology` of ``faces``,
    if known.
    """
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0:
        return False
    topo = edge_topology(f, n_vertices) if topology is None else topology
    if (topo.count > 2).any():
        return False
    chi, loops, pinch = _boundary_stats(f, n_vertices, topo)
    return chi == 1 and loops == 1 and pinch == 0


def _clean_faces(
    f: np.ndarray,
    n: int,
    keep_f: np.ndarray,
    topo: EdgeTopology,
    max_chord_part: float = 0.1,
    max_iter: int = 12,
) -> np.ndarray:
    """Grow / shrink a face selection of a disk until it is a disk itself.

    Edge use counts of the selection are bincounts over the disk's half-edge -> edge
    map (no sorting per iteration).
    """
    fa, fb, pair_edge = topo.face_pairs()
    he_edge = topo.he_edge.reshape(-1, 3)
    E = topo.edges
    k_e = len(E)
    on_bnd_face = (topo.count[he_edge] == 1).any(axis=1)
    vb = topo.boundary_vertices(n)
    touches_bnd = on_bnd_face | vb[f].any(axis=1)
    keep = keep_f.copy()
    for _ in range(max_iter):
        changed = False
        # 1. removed regions that never reach the outer boundary are holes: put back
        k, lab = _components(~keep, fa, fb)
        if k:
            reach = np.zeros(k + 1, dtype=bool)
            reach[lab[(~keep) & touches_bnd]] = True
            hole = (~keep) & ~reach[lab]
            if hole.any():
                keep |= hole
                changed = True
        # 2. largest edge-connected part
        k, lab = _components(keep, fa, fb)
        if k:
            sizes = np.bincount(lab[keep], minlength=k)
            big = int(np.argmax(sizes))
            drop = keep & (lab != big)
            if drop.any():
                keep &= ~drop
                changed = True
        # 3. pinch vertices (boundary passes twice): put their removed faces back
        cnt = np.bincount(he_edge[keep].ravel(), minlength=k_e)
        be = E[cnt == 1]
        deg = np.bincount(be.ravel(), minlength=n)
        pinch = deg > 2
        if pinch.any():
            add = (~keep) & pinch[f].any(axis=1)
            if add.any():
                keep |= add
                changed = True
                continue
        # 4. chords: interior edges of the selection joining two of its boundary vertices
        bmask = np.zeros(n, dtype=bool)
        bmask[be.ravel()] = True
        chord = (cnt == 2) & bmask[E[:, 0]] & bmask[E[:, 1]]
        if chord.any():
            ok = keep[fa] & keep[fb] & ~chord[pair_edge]
            m = len(f)
            g = sp.coo_matrix((np.ones(ok.sum()), (fa[ok], fb[ok])), shape=(m, m))
            kk, lab2 = csgraph.connected_components(g, directed=False)
            lab2 = np.where(keep, lab2, -1)
            sizes = np.bincount(lab2[keep], minlength=kk)
            big = int(np.argmax(sizes))
            small = (
                keep & (lab2 != big) & (sizes[np.maximum(lab2, 0)] < max_chord_part * keep.sum())
            )
            if small.any():
                keep &= ~small
                changed = True
        if not changed:
            break
    return keep


def trim_to_arch(work: WorkMesh, **params: float) -> WorkMesh:
    """Remove palate, tongue flaps and deep gum so the boundary runs around the arch.

    Parameters
    ----------
    work : WorkMesh
        A repaired disk (one boundary loop, holes filled).
    **params
        Overrides of :func:`arch_keep_mask` (``seed_mm``, ``geodesic_mm``,
        ``band_mm``, ``envelope_drop_mm``, ``n_sectors``).

    Returns
    -------
    WorkMesh
        The trimmed disk.  ``vertex_map`` / ``face_map`` still point into the
        original mesh; removed original vertices are appended to
        ``trimmed_vertices``; repair steps ``trim_palate`` (removed vertices on
        the lingual side of the crowns: palate, tongue) and ``trim_gum``
        (buccal / deep gum) and ``trim_clip`` (ears / flaps cut at chords) are
        added with their vertex counts.  When the input is not a disk or the
        clean-up fails, the input comes back unchanged plus a ``trim_skipped``
        step.
    """
    v, f = _check(work.vertices, work.faces)
    n = len(v)
    topo = edge_topology(f, n)
    if not is_disk(f, n, topo):
        return _with_step(work, RepairStep("trim_skipped", 0, "input is not a single disk"))
    keep_v, info = arch_keep_mask(v, f, topology=topo, **params)  # type: ignore[arg-type]
    keep_f0 = keep_v[f].any(axis=1)
    keep_f = _clean_faces(f, n, keep_f0, topo)
    if not keep_f.any() or not is_disk(f[keep_f], n):
        return _with_step(work, RepairStep("trim_skipped", 0, "clean-up did not give a disk"))
    if keep_f.all():
        return _with_step(work, RepairStep("trim_gum", 0, "nothing to trim"))
    nf = f[keep_f]
    used = np.zeros(n, dtype=bool)
    used[nf.ravel()] = True
    remap = -np.ones(n, dtype=np.int64)
    remap[used] = np.arange(int(used.sum()))
    removed = ~used
    by_mask = removed & ~keep_v
    clipped = removed & keep_v
    orig = np.asarray(work.vertex_map, dtype=np.int64)
    trimmed = orig[removed]
    trimmed = trimmed[trimmed >= 0]
    steps = list(work.repairs)
    lp = int((by_mask & info["lingual"]).sum())
    lg = int((by_mask & ~info["lingual"]).sum())
    if lp:
        steps.append(RepairStep("trim_palate", lp, "palate / tongue side, far from the crowns"))
    if lg:
        steps.append(RepairStep("trim_gum", lg, "gum far below or away from the crowns"))
    if clipped.any():
        steps.append(
            RepairStep("trim_clip", int(clipped.sum()), "ears / flaps cut off at boundary chords")
        )
    return WorkMesh(
        vertices=v[used],
        faces=remap[nf],
        vertex_map=orig[used],
        face_map=np.asarray(work.face_map, dtype=np.int64)[keep_f],
        trimmed_vertices=sorted_unique(
            np.concatenate([np.asarray(work.trimmed_vertices, np.int64), trimmed])
        ),
        repairs=steps,
    )


def _with_step(work: WorkMesh, step: RepairStep) -> WorkMesh:
    return WorkMesh(
        vertices=work.vertices,
        faces=work.faces,
        vertex_map=work.vertex_map,
        face_map=work.face_map,
        trimmed_vertices=work.trimmed_vertices,
        repairs=[*work.repairs, step],
    )
