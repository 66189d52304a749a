"""Crown and gum on the optical scan by bending-function region growing (paper 002 §3.2, Eq. 6).

The paper separates teeth from gum by growing face regions from markers across the face
adjacency and stopping at the "minima rule" boundaries: creases where the surface bends
concavely, which is where a crown meets the gum and where two crowns meet. Eq. 6 gives the
relative bending of two faces ``f1``, ``f2`` that share the edge ``AC``, with unit normals
``n1``, ``n2`` and ``B`` the vertex of ``f2`` off that edge::

    H(f1, f2) = (n1 . n2 - 1) / 2   if n1 . AB <= 0   (convex fold, H in [-1, 0])
                (1 - n1 . n2) / 2   if n1 . AB >  0   (concave fold, H in [0, 1])

Here the markers come from the registered CT teeth (:func:`toothseg.ct.fusion.cosegment`):
faces deep inside a co-segmented crown seed that tooth, faces far from every crown seed the
gum. The growth is a multi-source shortest-path competition on the face graph (scipy's
Dijkstra, vectorised; the paper's stack flood is its unweighted form): a step costs the
centroid distance in mm plus ``crease_mm`` per radian of the edge's concave fold beyond a
background rate. Crossing a crease costs in proportion to its angle, whatever the
tessellation, so the regions meet on the concave creases. The normals are those of a copy
smoothed over ``SMOOTH_MM`` (the paper smooths first too, Eq. 4-5). The paper's markers
were placed interactively; ours are automatic, and this method, the plain co-segmentation
and our U-Net pipeline are compared in ``benchmarks/bench_crowns.py``.
"""

from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from toothseg.ct.surface import laplacian_smooth
from toothseg.geometry.labels import face_labels_from_vertex_labels, vertex_labels_from_face_labels
from toothseg.geometry.topology import DualGraph, dual_graph, face_normals

#: background concave bending (rad / mm) that costs nothing: the fold angle of an edge
#: (from Eq. 6, ``theta = arccos(1 - 2 H)``) counts only beyond this rate times the edge's
#: length (a concave radius of 2 mm after the smoothing; gum and noise stay below it)
CREASE_RAD_PER_MM = 0.5
#: extra path length (mm) per radian of concave fold beyond the background: crossing a
#: crown-gum crease (40-60 degrees) costs 10-20 mm, whatever the tessellation, because the
#: fold angles of the edges across a crease add up to the crease's own angle
CREASE_MM = 20.0
#: faces farther than this (mm) from another label's vertices are markers
CORE_MM = 1.0
#: the normals of Eq. 6 are taken after Laplacian smoothing (Eq. 4-5) over about this length
#: (mm), as the paper smooths before it bends: 5-20 µm of scanner noise on 0.1-0.3 mm edges
#: otherwise makes every edge a crease
SMOOTH_MM = 0.3


def smoothing_iterations(
    vertices: np.ndarray, faces: np.ndarray, smooth_mm: float, lam: float = 0.5
) -> int:
    """Umbrella steps (Eq. 5, factor ``lam``) that diffuse the surface over ``smooth_mm``.

    One step spreads a vertex over about ``lam`` times its squared edge length, so
    ``k = (smooth_mm / edge)² / lam`` steps reach ``smooth_mm`` whatever the tessellation
    (the median edge length, capped at 200 steps).
    """
    if smooth_mm <= 0 or len(faces) == 0:
        return 0
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    edge = float(np.median(np.linalg.norm(v[f] - v[np.roll(f, 1, axis=1)], axis=2)))
    if edge <= 0:
        return 0
    return int(min(200, np.ceil((smooth_mm / edge) ** 2 / lam)))


def bending(
    vertices: np.ndarray,
    faces: np.ndarray,
    graph: DualGraph | None = None,
    smooth_mm: float = SMOOTH_MM,
) -> tuple[DualGraph, np.ndarray]:
    """Relative bending of every pair of faces across an interior edge (Eq. 6).

    Parameters
    ----------
    vertices : (n, 3) float64, mm
    faces : (m, 3) int64
    graph : the mesh's :class:`~toothseg.geometry.topology.DualGraph`, built when omitted.
    smooth_mm : the normals and positions are those of a copy smoothed by the umbrella
        operator over about this length (:func:`smoothing_iterations`); 0 = as given.

    Returns
    -------
    graph : DualGraph
        ``graph.fa[i]``, ``graph.fb[i]`` are the faces of arc ``i``.
    h : (k,) float64
        ``H(fa, fb)`` in [-1, 1]: negative convex, positive concave, 0 flat.
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    g = dual_graph(v, f) if graph is None else graph
    k = smoothing_iterations(v, f, smooth_mm)
    if k:
        v = laplacian_smooth(v, f, iterations=k)
    n = face_normals(v, f)
    n1, n2 = n[g.fa], n[g.fb]
    fb = f[g.fb]
    off = (fb != g.ea[:, None]) & (fb != g.eb[:, None])
    # the corner of fb off the shared edge (the first, for a degenerate face)
    b = fb[np.arange(len(fb)), np.argmax(off, axis=1)]
    ab = v[b] - v[g.ea]
    cos = np.einsum("ij,ij->i", n1, n2)
    side = np.einsum("ij,ij->i", n1, ab)
    h = np.where(side <= 0.0, (cos - 1.0) / 2.0, (1.0 - cos) / 2.0)
    return g, h


def grow_regions(
    vertices: np.ndarray,
    faces: np.ndarray,
    seeds: np.ndarray,
    crease_rad_per_mm: float = CREASE_RAD_PER_MM,
    crease_mm: float = CREASE_MM,
    graph: DualGraph | None = None,
    smooth_mm: float = SMOOTH_MM,
) -> np.ndarray:
    """Grow labelled marker faces over the whole mesh, meeting on concave creases.

    Parameters
    ----------
    vertices : (n, 3) float64, mm
    faces : (m, 3) int64
    seeds : (m,) int, the marker label of each face, ``-1`` where unmarked.
    crease_rad_per_mm : concave fold rate (rad / mm of centroid distance) that costs nothing.
    crease_mm : extra path length (mm) per radian of concave fold beyond that.
    graph : the mesh's dual graph, built when omitted.
    smooth_mm : see :func:`bending`.

    Returns
    -------
    (m,) int64: the label of the marker that reaches each face first; ``-1`` for faces in a
    component of the mesh without markers.
    """
    seeds = np.asarray(seeds, np.int64)
    m = len(faces)
    if seeds.shape != (m,):
        raise ValueError(f"seeds must have one entry per face ({m}), not shape {seeds.shape}")
    if not (seeds >= 0).any():
        return np.full(m, -1, np.int64)
    g, h = bending(vertices, faces, graph, smooth_mm)
    # only the unmarked faces and the markers at their rim take part: a marker's label is
    # final, so the rest of the mesh never enters the shortest-path search
    free = seeds < 0
    arc = free[g.fa] | free[g.fb]
    fa, fb = g.fa[arc], g.fb[arc]
    nodes = np.unique(np.r_[fa, fb])
    out = seeds.copy()
    if nodes.size == 0:
        return out
    local = np.full(m, -1, np.int64)
    local[nodes] = np.arange(nodes.size)
    theta = np.arccos(np.clip(1.0 - 2.0 * np.abs(h[arc]), -1.0, 1.0))
    fold = np.where(h[arc] > 0, np.maximum(theta - crease_rad_per_mm * g.step[arc], 0.0), 0.0)
    w = g.step[arc] + crease_mm * fold + 1e-9
    la, lb = local[fa], local[fb]
    k = nodes.size
    adj = sparse.coo_matrix((np.r_[w, w], (np.r_[la, lb], np.r_[lb, la])), shape=(k, k))
    src = np.flatnonzero(seeds[nodes] >= 0)
    if src.size == 0:
        return out
    _, _, sources = dijkstra(
        adj.tocsr(), directed=False, indices=src, min_only=True, return_predecessors=True
    )
    ok = sources >= 0
    out[nodes[ok]] = seeds[nodes[sources[ok]]]
    return out


def crown_markers(
    vertices: np.ndarray, faces: np.ndarray, vertex_labels: np.ndarray, core_mm: float = CORE_MM
) -> np.ndarray:
    """Marker faces from a first labelling: the faces well inside each label's region.

    Parameters
    ----------
    vertices : (n, 3) float64, mm
    faces : (m, 3) int64
    vertex_labels : (n,) int, 0 = gum, FDI otherwise (e.g. the co-segmentation).
    core_mm : a face is a marker when its centroid lies farther than this from every
        vertex of another label.

    Returns
    -------
    (m,) int64: marker label per face (0 = gum marker), ``-1`` unmarked.
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    lab = np.asarray(vertex_labels, np.int64)
    fl = face_labels_from_vertex_labels(f, lab).astype(np.int64)
    cen = v[f].mean(axis=1)
    out = np.full(len(f), -1, np.int64)
    for code in np.unique(fl):
        own = fl == code
        other = np.flatnonzero(lab != code)
        if other.size == 0:
            out[own] = code
            continue
        d, _ = cKDTree(v[other]).query(cen[own], distance_upper_bound=core_mm, workers=1)
        idx = np.flatnonzero(own)
        out[idx[~np.isfinite(d)]] = code
    return out


def bending_segmentation(
    vertices: np.ndarray,
    faces: np.ndarray,
    vertex_labels: np.ndarray,
    core_mm: float = CORE_MM,
    crease_rad_per_mm: float = CREASE_RAD_PER_MM,
    crease_mm: float = CREASE_MM,
    smooth_mm: float = SMOOTH_MM,
) -> np.ndarray:
    """Per-vertex crown / gum labels by Eq. 6 region growing from a first labelling's cores.

    Parameters
    ----------
    vertices : (n, 3) float64, mm
    faces : (m, 3) int64
    vertex_labels : (n,) int, the first labelling (0 = gum, FDI otherwise).
    core_mm, crease_rad_per_mm, crease_mm, smooth_mm : see :func:`crown_markers`,
        :func:`grow_regions` and :func:`bending`.

    Returns
    -------
    (n,) int16: FDI per vertex, 0 = gum (faces no marker reaches keep the first labelling).
    """
    f = np.asarray(faces, np.int64)
    lab = np.asarray(vertex_labels, np.int64)
    seeds = crown_markers(vertices, f, lab, core_mm)
    grown = grow_regions(vertices, f, seeds, crease_rad_per_mm, crease_mm, smooth_mm=smooth_mm)
    first = face_labels_from_vertex_labels(f, lab).astype(np.int64)
    grown = np.where(grown >= 0, grown, first)
    out = vertex_labels_from_face_labels(f, grown, len(lab))
    return np.asarray(out, np.int16)
