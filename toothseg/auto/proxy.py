"""Resolution invariance: segment a fine scan on a proxy at the training scale.

Clinics send scans at the scanner's own resolution (100k-500k faces, 0.1-0.3 mm
edges, 5-20 µm of noise); the U-Net was trained on scans with 0.8 mm edges.  The
per-vertex mean curvature has no physical scale: on 0.1 mm edges 10 µm of noise
swamps the creases between teeth, and the geometry image the U-Net sees changes.

So a scan whose median edge is shorter than :data:`PROXY_TRIGGER_MM` is segmented in
two scales:

1. **Proxy.**  Quadric decimation (``fast_simplification``) to a median edge of
   :data:`PROXY_EDGE_MM`, the training scans' own scale.  Repair, trim, the harmonic
   map, the curvature image, the U-Net, back-projection, the max-flow refinement and
   the FDI numbering all run on the proxy, exactly as on a training scan.  Quadric
   decimation averages the noise away: a 20 µm noise on 0.1 mm edges is far below
   the 0.8 mm scale of the proxy's curvature.
2. **Full resolution.**  Each input face takes the label of the proxy face nearest
   to its centroid, and a second max-flow cut (:func:`toothseg.auto.refine.refine_faces`)
   on the input's own dual graph moves every boundary within
   :data:`FULL_BAND_MM` / :data:`FULL_INWARD_MM` of the transferred one onto the
   input's edges.  Its capacities use the mean curvature of the input smoothed over a
   fixed physical radius, :data:`CREASE_SCALE_MM` (:func:`curvature_at_scale`), which
   sees the creases and not the noise.

Scans at the training scale (16k faces, ~0.8 mm) go through the one-scale pipeline
unchanged.  The scales used are written into the result (``scale`` in the JSON).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import scipy.sparse as sp

from toothseg.errors import InvalidMeshError
from toothseg.geometry.topology import face_areas, face_edge_keys

if TYPE_CHECKING:
    from toothseg.geometry.topology import DualGraph

__all__ = [
    "PROXY_EDGE_MM",
    "PROXY_TRIGGER_MM",
    "PROXY_SMOOTH_MM",
    "CREASE_SCALE_MM",
    "FULL_BAND_MM",
    "FULL_INWARD_MM",
    "ScaleInfo",
    "median_edge_mm",
    "needs_proxy",
    "antialias",
    "decimate_to_edge",
    "peel_boundary_spikes",
    "make_proxy",
    "Proxy",
    "nearest_face",
    "transfer_face_labels",
    "curvature_at_scale",
]

#: median edge of the proxy, mm (the 120 training scans: 0.75-0.85 mm, median 0.79)
PROXY_EDGE_MM = 0.8
#: mean face area / median edge**2 of the training scans (0.254 mm^2 / (0.80 mm)^2): the
#: proxy gets the training scans' face area at that edge, whatever the input's tessellation
AREA_PER_EDGE2 = 0.397
#: scale below which a fine scan's relief is smoothed away before it is decimated to the proxy,
#: mm (:func:`antialias`); 0 = off, the default.  0.4 mm (half the proxy's edge, the finest
#: relief the proxy can carry) was measured on 24 Dec 2026 with the shipped model, which was
#: trained without it: synthetic upper jaw seed 12 at 200k faces + 12 µm, 98.41 -> 99.46 %
#: (the last molar had spilled 83 mm^2 onto the gum), the other five synthetic jaws unchanged;
#: on 6 real scans x 7 finer / noisier variants neutral to slightly worse (mean DCD +0.004 mm,
#: in-sample).  Whether to turn it on is for a retraining with it (the training variants use
#: the same setting) to decide.
PROXY_SMOOTH_MM = 0.0
#: a boundary face whose longest edge is this many median edges long is a spike
SPIKE_EDGE_FACTOR = 5.0
#: scans whose median edge is below this are segmented on a proxy, mm
PROXY_TRIGGER_MM = 0.6
#: geodesic radius (Gaussian sigma) over which the full-resolution curvature is averaged, mm
CREASE_SCALE_MM = 0.25
#: outward band of the full-resolution cut around the transferred boundary, mm
FULL_BAND_MM = 2.0
#: how far the full-resolution cut may move inside a transferred tooth, mm
FULL_INWARD_MM = 0.5


@dataclass
class ScaleInfo:
    """The physical scales a segmentation was computed at (``scale`` in the result).

    Attributes
    ----------
    input_median_edge_mm : float
    proxy : bool
        Whether the image was built from a decimated proxy.
    image_median_edge_mm : float
        Median edge of the mesh the curvature image was built from.
    proxy_faces : int
        Faces of that mesh (the input's own count without a proxy).
    crease_scale_mm : float or None
        Radius of the curvature the full-resolution cut used (``None``: no second cut).
    smooth_mm : float or None
        Scale of the anti-aliasing before decimation (:func:`antialias`; 0 = none,
        ``None``: no proxy).
    """

    input_median_edge_mm: float
    proxy: bool
    image_median_edge_mm: float
    proxy_faces: int
    crease_scale_mm: float | None
    smooth_mm: float | None = None

    def to_dict(self) -> dict[str, object]:
        return {
            "input_median_edge_mm": round(self.input_median_edge_mm, 4),
            "proxy": self.proxy,
            "image_median_edge_mm": round(self.image_median_edge_mm, 4),
            "image_faces": int(self.proxy_faces),
            "crease_scale_mm": self.crease_scale_mm,
            "proxy_smooth_mm": self.smooth_mm,
        }


def median_edge_mm(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Median length of the mesh's non-degenerate half-edges.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int

    Returns
    -------
    float
        0 for a mesh without a non-degenerate edge.
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if f.size == 0:
        return 0.0
    # every k-th face: the median of ~60k edges is as good as that of all of them
    tri = v[f[:: max(1, len(f) // 20_000)]]
    length = np.linalg.norm(tri - np.roll(tri, -1, axis=1), axis=2).ravel()
    length = length[length > 0]
    return float(np.median(length)) if length.size else 0.0


def needs_proxy(median_edge: float, trigger_mm: float = PROXY_TRIGGER_MM) -> bool:
    """Whether a scan with this median edge is segmented on a proxy."""
    return 0.0 < median_edge < trigger_mm


def antialias(
    vertices: np.ndarray,
    faces: np.ndarray,
    scale_mm: float,
    median_edge: float | None = None,
    max_iterations: int = 64,
) -> np.ndarray:
    """The scan's vertices low-passed at ``scale_mm``, before decimation to the proxy (off
    by default, see :data:`PROXY_SMOOTH_MM`).

    Taubin smoothing (``trimesh.smoothing.filter_taubin``, lambda 0.5, mu -0.53, which
    does not shrink) with ``ceil((scale_mm / median_edge) ** 2)`` iterations: a diffusion
    spreads over about the square root of its iteration count in edges, so the scale is
    the same in millimetres at every resolution (2 iterations at 0.25 mm edges, 5 at
    0.17 mm).  Relief finer than the proxy's edge cannot be represented on it; left in,
    scanner noise aliases into its curvature.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int
    scale_mm : float
        0 returns a copy unchanged.
    median_edge : float, optional
        :func:`median_edge_mm` of the input, when the caller has it.
    max_iterations : int

    Returns
    -------
    (n, 3) float64
        Vertices in no face are returned as they are.
    """
    import trimesh

    v = np.array(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if scale_mm < 0:
        raise ValueError(f"scale_mm must be >= 0, got {scale_mm}")
    if scale_mm == 0 or len(f) == 0:
        return v
    med = median_edge_mm(v, f) if median_edge is None else float(median_edge)
    if not med > 0:
        raise ValueError(f"the median edge must be positive, got {med}")
    n_it = int(min(max_iterations, np.ceil((scale_mm / med) ** 2)))
    used, inv = np.unique(f, return_inverse=True)
    tm = trimesh.Trimesh(v[used], inv.reshape(-1, 3), process=False)
    lap = trimesh.smoothing.laplacian_calculation(tm, equal_weight=True)
    trimesh.smoothing.filter_taubin(tm, lamb=0.5, nu=0.53, iterations=n_it, laplacian_operator=lap)
    v[used] = np.asarray(tm.vertices, np.float64)
    return v


def decimate_to_edge(
    vertices: np.ndarray,
    faces: np.ndarray,
    edge_mm: float = PROXY_EDGE_MM,
    median_edge: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Quadric decimation of a fine scan to a median edge of about ``edge_mm``.

    Degenerate faces (a repeated corner) are dropped first.  The face count is
    the surface area over the training scans' mean face area at that median edge,
    ``area / (AREA_PER_EDGE2 * edge_mm**2)``: a count derived from the input's own
    median edge would depend on its tessellation (an anisotropic quadric remesh
    has many short edges and came out at half the training scans' face count).

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int
    edge_mm : float
    median_edge : float, optional
        :func:`median_edge_mm` of the input, when the caller has it.

    Returns
    -------
    vertices : (n', 3) float64
    faces : (m', 3) int64
    """
    import fast_simplification

    v = np.ascontiguousarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    ok = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])
    f = f[ok]
    if len(f) == 0:
        raise InvalidMeshError("mesh has no non-degenerate faces")
    med = median_edge_mm(v, f) if median_edge is None else float(median_edge)
    if not (edge_mm > 0 and med > 0):
        raise ValueError(f"edge_mm and the median edge must be positive, got {edge_mm}, {med}")
    area = float(face_areas(v, f).sum())
    target = max(4, int(round(area / (AREA_PER_EDGE2 * edge_mm**2))))
    if target >= len(f):
        return v.copy(), f.copy()
    # unused vertices would stay in the output; index the used ones only
    used, inv = np.unique(f, return_inverse=True)
    pv, pf = fast_simplification.simplify(
        v[used], inv.reshape(-1, 3).astype(np.int32), target_count=target
    )
    return np.asarray(pv, np.float64), np.asarray(pf, np.int64)


def peel_boundary_spikes(
    vertices: np.ndarray,
    faces: np.ndarray,
    median_edge: float | None = None,
    factor: float = SPIKE_EDGE_FACTOR,
    max_rounds: int = 64,
) -> np.ndarray:
    """Faces to keep after peeling long, thin spikes off the open boundary.

    A boundary face whose longest edge is over ``factor`` median edges long is
    removed, and again on the boundary that removal exposes, until none is left.
    Such spikes come from meshing artefacts at a scan's rim: trimesh's Loop
    subdivision, for one, gives a boundary vertex with three boundary neighbours
    weights that do not sum to one and throws it up to 20 mm off the scan, and
    the spike then drags the arch ends (paper 000, Eq. 2) out into the gum.  A rim
    without spikes is left alone (the 120 training scans: longest boundary edge
    at most 3.4 median edges; nothing peeled).  The test is relative to the tessellation on
    purpose: it finds faces much larger than their neighbours, at any scale.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int
    median_edge : float, optional
        :func:`median_edge_mm` of the mesh, when the caller has it.
    factor : float
    max_rounds : int
        Bound on the peeling rounds (each exposes one more ring).

    Returns
    -------
    keep : (m,) bool
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    keep = np.ones(len(f), dtype=bool)
    if len(f) == 0:
        return keep
    med = median_edge_mm(v, f) if median_edge is None else float(median_edge)
    p0, p1, p2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    longest2 = np.maximum.reduce(
        [np.einsum("ij,ij->i", a - b, a - b) for a, b in ((p1, p0), (p2, p1), (p0, p2))]
    )
    cand = np.flatnonzero(longest2 > (factor * med) ** 2)
    if cand.size == 0:
        return keep
    # faces per edge, for the candidates' edges only: every face on such an edge has
    # a corner among the candidates' vertices
    mark = np.zeros(len(v), dtype=bool)
    mark[f[cand].ravel()] = True
    all_keys = np.sort(face_edge_keys(f[mark[f].any(axis=1)], len(v)).ravel())
    cand_keys, cand_edges = np.unique(face_edge_keys(f[cand], len(v)), return_inverse=True)
    cand_edges = cand_edges.reshape(-1, 3)
    count = np.searchsorted(all_keys, cand_keys, "right") - np.searchsorted(
        all_keys, cand_keys, "left"
    )
    alive = np.ones(cand.size, dtype=bool)
    for _ in range(max_rounds):
        drop = alive & (count[cand_edges] == 1).any(axis=1)
        if not drop.any():
            break
        alive &= ~drop
        np.subtract.at(count, cand_edges[drop].ravel(), 1)
    keep[cand[~alive]] = False
    return keep


class Proxy(NamedTuple):
    """What :func:`make_proxy` returns.

    Attributes
    ----------
    vertices : (n', 3) float64
    faces : (m', 3) int64
    face_labels : (m',) int32 or None
        The input's labels carried to the proxy, when given.
    kept : (m,) bool
        Per input face: False where :func:`peel_boundary_spikes` peeled it.
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_labels: np.ndarray | None
    kept: np.ndarray


def make_proxy(
    vertices: np.ndarray,
    faces: np.ndarray,
    edge_mm: float = PROXY_EDGE_MM,
    median_edge: float | None = None,
    face_labels: np.ndarray | None = None,
    smooth_mm: float = PROXY_SMOOTH_MM,
) -> Proxy:
    """The proxy a fine scan is segmented on: spikes peeled, low-passed, then decimated.

    The one recipe for the pipeline and the training variants
    (:func:`peel_boundary_spikes`, :func:`antialias`, then :func:`decimate_to_edge`).

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int
    edge_mm : float
    median_edge : float, optional
    face_labels : (m,) int, optional
        Labels of ``faces``, carried to the proxy (:func:`transfer_face_labels`).
    smooth_mm : float
        Scale of :func:`antialias` (0: none).

    Returns
    -------
    Proxy
    """
    med = median_edge_mm(vertices, faces) if median_edge is None else float(median_edge)
    rim = peel_boundary_spikes(vertices, faces, med)
    src = np.asarray(faces, np.int64)[rim]
    smooth = antialias(vertices, src, smooth_mm, med) if smooth_mm > 0 else vertices
    pv, pf = decimate_to_edge(smooth, src, edge_mm, med)
    plab = None
    if face_labels is not None:
        plab = transfer_face_labels(vertices, src, np.asarray(face_labels)[rim], pv, pf)
    return Proxy(pv, pf, plab, rim)


def nearest_face(src_vertices: np.ndarray, src_faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Index of the source face whose centroid is nearest to each point.

    Parameters
    ----------
    src_vertices : (n, 3) float64
    src_faces : (m, 3) int
    points : (p, 3) float64

    Returns
    -------
    (p,) int64
    """
    from scipy.spatial import cKDTree

    cen = np.asarray(src_vertices, np.float64)[np.asarray(src_faces, np.int64)].mean(axis=1)
    _, idx = cKDTree(cen).query(np.asarray(points, np.float64), workers=-1)
    return np.asarray(idx, np.int64)


def transfer_face_labels(
    src_vertices: np.ndarray,
    src_faces: np.ndarray,
    src_face_labels: np.ndarray,
    dst_vertices: np.ndarray,
    dst_faces: np.ndarray,
) -> np.ndarray:
    """Per-face labels of one mesh carried to another surface of the same scan.

    Each destination face takes the label of the source face whose centroid is
    nearest to its own (:func:`nearest_face`).

    Parameters
    ----------
    src_vertices : (n, 3) float64
    src_faces : (m, 3) int
    src_face_labels : (m,) int
    dst_vertices : (n', 3) float64
    dst_faces : (m', 3) int

    Returns
    -------
    (m',) int32
    """
    lab = np.asarray(src_face_labels)
    if lab.shape != (len(src_faces),):
        raise ValueError(f"src_face_labels must have shape ({len(src_faces)},), got {lab.shape}")
    dv = np.asarray(dst_vertices, np.float64)
    near = nearest_face(src_vertices, src_faces, dv[np.asarray(dst_faces, np.int64)].mean(axis=1))
    result: np.ndarray = lab[near].astype(np.int32)
    return result


def _smoothing_operator(vertices: np.ndarray, edges: np.ndarray) -> tuple[sp.csr_matrix, float]:
    """Lazy random-walk averaging ``x <- (x + mean of the neighbours) / 2`` and the mean edge."""
    v = np.asarray(vertices, np.float64)
    e = edges
    n = len(v)
    a = sp.coo_matrix(
        (np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n)
    ).tocsr()
    deg = np.asarray(a.sum(axis=1)).ravel()
    inv = np.divide(0.5, deg, out=np.zeros(n), where=deg > 0)
    p = sp.diags(inv) @ a + sp.diags(np.where(deg > 0, 0.5, 1.0))
    length = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    return p.tocsr(), float(length.mean()) if length.size else 0.0


def curvature_at_scale(
    vertices: np.ndarray,
    faces: np.ndarray,
    scale_mm: float = CREASE_SCALE_MM,
    max_steps: int = 400,
) -> np.ndarray:
    """Signed mean curvature averaged over a fixed geodesic radius, in 1/mm.

    The cotangent mean curvature of every vertex
    (:func:`toothseg.geometry.curvature.mean_curvature`)
    is diffused by lazy random-walk steps on the mesh graph; one step spreads a value
    over a variance of about ``ē² / 2`` (``ē`` the mean edge), so
    ``ceil(2 scale² / ē²)`` steps average it over a Gaussian of sigma ``scale_mm``
    whatever the resolution.  Noise of a few µm on 0.1 mm edges, which gives the
    per-vertex estimate an error of several 1/mm, averages out; a crease between two
    teeth, ~0.5 mm wide, stays.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int
    scale_mm : float
        Gaussian sigma of the averaging, mm.
    max_steps : int
        Cap on the diffusion steps (a coarse mesh needs none).

    Returns
    -------
    (n,) float64
    """
    from toothseg.geometry.curvature import mean_curvature
    from toothseg.geometry.topology import edge_topology

    if not scale_mm > 0:
        raise ValueError(f"scale_mm must be positive, got {scale_mm}")
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    topo = edge_topology(f, len(v))
    h = mean_curvature(v, f, topology=topo)
    p, mean_edge = _smoothing_operator(v, topo.edges)
    if mean_edge <= 0:
        return h
    steps = int(min(max_steps, np.ceil(2.0 * (scale_mm / mean_edge) ** 2)))
    for _ in range(steps):
        h = p @ h
    return np.asarray(h, np.float64)


def _dual_adjacency(g: DualGraph) -> sp.csr_matrix:
    """Symmetric face-to-face graph of a dual graph, weighted by centroid distance (mm)."""
    w = np.maximum(g.step, 1e-9)
    return sp.csr_matrix(
        (np.r_[w, w], (np.r_[g.fa, g.fb], np.r_[g.fb, g.fa])), shape=(g.n_faces, g.n_faces)
    )


def boundary_band(
    vertices: np.ndarray, faces: np.ndarray, face_labels: np.ndarray, width_mm: float
) -> np.ndarray:
    """Faces within ``width_mm`` (centroid to centroid, over the dual graph) of a label change.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int
    face_labels : (m,) int
    width_mm : float

    Returns
    -------
    (m,) bool
    """
    from scipy.sparse.csgraph import dijkstra

    from toothseg.geometry.topology import dual_graph

    lab = np.asarray(face_labels)
    g = dual_graph(vertices, faces)
    m = len(lab)
    cross = lab[g.fa] != lab[g.fb]
    seeds = np.unique(np.r_[g.fa[cross], g.fb[cross]])
    out = np.zeros(m, bool)
    if seeds.size == 0:
        return out
    d = dijkstra(
        _dual_adjacency(g), directed=True, indices=seeds, min_only=True, limit=float(width_mm)
    )
    out[np.isfinite(d)] = True
    return out


def refine_full_resolution(
    vertices: np.ndarray,
    faces: np.ndarray,
    face_instances: np.ndarray,
    band: np.ndarray,
    scale_mm: float = CREASE_SCALE_MM,
    band_mm: float = FULL_BAND_MM,
    inward_mm: float = FULL_INWARD_MM,
    capacity: str = "curvature",
) -> np.ndarray:
    """Max-flow cut of the transferred boundaries on the full-resolution faces of a band.

    Only the faces in ``band`` (a margin wider than ``band_mm + inward_mm`` around
    every transferred boundary) are cut again; the others keep their labels.  The
    band is cut out as a sub-mesh, so the curvature (:func:`curvature_at_scale`), the
    dual graph and the cut cost in proportion to the boundary length, not the scan.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    face_instances : (m,) int
        Transferred instance per face, 0 = gum.
    band : (m,) bool
    scale_mm, band_mm, inward_mm : float
        See :data:`CREASE_SCALE_MM`, :data:`FULL_BAND_MM`, :data:`FULL_INWARD_MM`.
    capacity : {"curvature", "fcc"}

    Returns
    -------
    (m,) int32
    """
    from scipy.sparse.csgraph import dijkstra

    from toothseg.auto.refine import refine_faces
    from toothseg.geometry.topology import dual_graph

    out = np.asarray(face_instances).astype(np.int32).copy()
    sel = np.flatnonzero(band)
    if sel.size == 0:
        return out
    f = np.asarray(faces, np.int64)[sel]
    used, inv = np.unique(f, return_inverse=True)
    sv, sf = np.asarray(vertices, np.float64)[used], inv.reshape(-1, 3)
    crease = curvature_at_scale(sv, sf, scale_mm)
    g = dual_graph(sv, sf)
    pre = out[sel]
    if inward_mm > 0:
        # erode every tooth by inward_mm from its rim, then let the cut grow it back by
        # inward_mm + band_mm: a cut that may also move inwards (refine_faces'
        # inward_mm) would tie the faces where two teeth touch to the sink and open a
        # gum gap between them
        cross = pre[g.fa] != pre[g.fb]
        rim = np.unique(np.r_[g.fa[cross], g.fb[cross]])
        rim = rim[pre[rim] > 0]
        if rim.size:
            d = dijkstra(
                _dual_adjacency(g),
                directed=True,
                indices=rim,
                min_only=True,
                limit=float(inward_mm),
            )
            eroded = np.where(np.isfinite(d) & (pre > 0), 0, pre)
            # a tooth that would vanish keeps its transferred faces
            gone = np.setdiff1d(np.unique(pre[pre > 0]), np.unique(eroded[eroded > 0]))
            keep_back = np.isin(pre, gone)
            eroded[keep_back] = pre[keep_back]
            pre = eroded
    out[sel] = refine_faces(
        sv, sf, pre, crease, capacity=capacity, band_mm=band_mm + inward_mm, on="faces", graph=g
    )
    return out
