"""Paper 000's vertex-level variants, kept for the benchmarks and their tests; production
(:func:`toothseg.segment`) works on faces (:func:`toothseg.auto.backproject.image_to_faces`,
:func:`toothseg.auto.refine.refine_faces`).

* :func:`image_to_vertices`: each vertex takes the majority instance of the pixels that
  show its faces (barycentric weights optional).
* :func:`refine`: the max-flow min-cut of paper 000 §4.2 on the mesh's vertices (Eq. 10-13),
  within a geodesic band around each tooth; on the real-scan oracle it trails the face cut
  by about 0.8 points of Eq. 14 accuracy (benchmarks/bench_refine.py).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, dijkstra

from toothseg.auto.backproject import _check_image, propagate_over_mesh
from toothseg.auto.refine import _check_inputs, _min_cut_source_side, edge_capacities
from toothseg.errors import InvalidMeshError
from toothseg.geometry.topology import mesh_edges

__all__ = ["DEFAULT_BAND_MM", "image_to_vertices", "refine"]

#: default width of the outward fuzzy band in mm (tuned by benchmarks/bench_refine.py)
DEFAULT_BAND_MM = 4.0


def image_to_vertices(
    instances_img: np.ndarray,
    pix2face: np.ndarray,
    faces: np.ndarray,
    n_vertices: int,
    bary: np.ndarray | None = None,
) -> np.ndarray:
    """Per-vertex instance from an image-space instance mask.

    Parameters
    ----------
    instances_img : (H, W) int
        Instance per pixel, 0 = background (gum).
    pix2face : (H, W) int64
        Face shown by each pixel, -1 where no face.
    faces : (m, 3) int64
    n_vertices : int
    bary : (H, W, 3) float, optional
        Barycentric coordinates of the pixel centre in its face; when given each
        pixel's vote for a vertex is weighted by the vertex's coordinate.

    Returns
    -------
    (n_vertices,) int32
        Instance per vertex, 0 = gum.  Vertices with no pixel vote take the
        majority label of their neighbours (iterated); a mesh component without
        any vote is gum.
    """
    img, p2f, f = _check_image(instances_img, pix2face, faces)
    n = int(n_vertices)
    if n <= 0 or f.min() < 0 or f.max() >= n:
        raise InvalidMeshError(f"face indices must lie in [0, {n - 1}]")
    valid = p2f.ravel() >= 0
    pf = p2f.ravel()[valid]
    pl = img.ravel()[valid].astype(np.int64)
    if bary is None:
        w = np.ones((len(pf), 3))
    else:
        bc = np.asarray(bary, dtype=np.float64)
        if bc.shape != img.shape + (3,):
            raise ValueError(f"bary must have shape {img.shape + (3,)}, got {bc.shape}")
        w = np.clip(bc.reshape(-1, 3)[valid], 0.0, None)
        w = w + 1e-9  # a pixel always votes a little for all three corners
    uniq, code = np.unique(pl, return_inverse=True)
    c = len(uniq)
    lab = np.zeros(n, np.int64)
    known = np.zeros(n, bool)
    if len(pf):
        vid = f[pf].astype(np.int64)  # (p, 3)
        votes = np.bincount(
            (vid * c + code[:, None]).ravel(), weights=w.ravel(), minlength=n * c
        ).reshape(n, c)
        known = votes.sum(axis=1) > 0
        lab[known] = uniq[np.argmax(votes[known], axis=1)]
    if known.all():
        return lab.astype(np.int32)
    return propagate_over_mesh(lab, known, f)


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
        raise ValueError(f"capacity must be 'curvature' or 'fcc', got {capacity!r}")
    if band_rings is not None:
        if int(band_rings) < 1:
            raise ValueError(f"band_rings must be >= 1, got {band_rings}")
    width = DEFAULT_BAND_MM if band_mm is None else float(band_mm)
    if not width > 0:
        raise ValueError(f"band_mm must be positive, got {band_mm}")
    if not inward_mm >= 0:
        raise ValueError(f"inward_mm must be >= 0, got {inward_mm}")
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
            rim = np.flatnonzero(
                mi & (np.asarray(both.multiply(~mi[None, :]).sum(axis=1)).ravel() > 0)
            )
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


def _drop_fragments(
    labels: np.ndarray, prelim: np.ndarray, a: np.ndarray, b: np.ndarray, n: int
) -> np.ndarray:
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


# =========================================================================== face level
#
