"""Iso-surfaces of a CT volume (paper 002 §3.1): threshold, marching cubes, normals, smoothing.

* :func:`tooth_threshold` picks the tooth iso-value from the histogram.
* :func:`marching_cubes_mm` runs scikit-image's marching cubes with the voxel spacing and
  maps the vertices to world millimetres; :func:`gradient_normals` gives each vertex the
  normalised intensity gradient (Eq. 1-3: central differences, trilinear interpolation).
* :func:`laplacian_smooth` is the umbrella operator of Eq. 4-5; :func:`taubin_smooth`
  alternates a shrinking and an inflating umbrella step and keeps the volume;
  :func:`decimate` reduces the face count with fast-simplification.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy import ndimage as ndi

from toothseg.errors import NoTeethError
from toothseg.geometry.topology import edge_topology, face_normals, half_edge_ends

#: the smallest HU that counts as tooth-dense (dentin is 1500-2000 HU, enamel above)
TOOTH_MIN_HU = 1200.0
#: at least this much tooth-dense material (mm³), about one small incisor crown
TOOTH_MIN_VOLUME_MM3 = 60.0
_CLIP = (-1000.0, 3500.0)
#: mineral (bone, teeth) is above this; soft tissue and water below
HARD_TISSUE_HU = 300.0


def _otsu(values: np.ndarray) -> float:
    from skimage.filters import threshold_otsu

    return float(threshold_otsu(values, nbins=512))


@dataclass
class Threshold:
    """How the tooth threshold was chosen (all HU)."""

    value: float
    hard_tissue: float  # Otsu between soft tissue and mineral
    otsu_tooth: float  # Otsu between bone and tooth among mineral voxels
    bone_mean: float
    tooth_mean: float
    enamel: float  # Otsu between dentin and enamel among tooth voxels


def _tissue_samples(smoothed: np.ndarray, max_samples: int) -> np.ndarray:
    """Step 1 of :func:`tooth_threshold`: clipped, subsampled voxels above -500 HU."""
    flat = smoothed.reshape(-1)
    v = np.clip(flat[:: max(1, flat.size // max_samples)], *_CLIP)
    result: np.ndarray = v[v > -500.0]
    return result


def hard_tissue_level(smoothed: np.ndarray, max_samples: int = 4_000_000) -> float:
    """The soft tissue / mineral split (HU): Otsu over the voxels above -500 HU, at most
    :data:`HARD_TISSUE_HU` (step 2 of :func:`tooth_threshold`).
    """
    v = _tissue_samples(smoothed, max_samples)
    return min(_otsu(v), HARD_TISSUE_HU) if v.size > 100 else HARD_TISSUE_HU


def tooth_threshold(smoothed: np.ndarray, max_samples: int = 4_000_000) -> Threshold:
    """Tooth iso-value from the volume's histogram.

    1. Values are clipped to [-1000, 3500] HU (metal streaks and fillings saturate) and
       subsampled to at most ``max_samples`` voxels.
    2. Otsu over the voxels above -500 HU separates soft tissue from mineral (at most
       300 HU: with much soft tissue Otsu would split the bone).
    3. Otsu over the mineral voxels separates bone from tooth (dentin and enamel).
    4. The threshold is the deepest valley of the histogram (10 HU bins, Gaussian-smoothed,
       sigma 40 HU) within 150 HU of that split.
    5. ``enamel`` is Otsu over the voxels above the threshold, below 3500 HU.

    Parameters
    ----------
    smoothed : (I, J, K) float32 HU, lightly smoothed.

    Raises
    ------
    NoTeethError
        Fewer than two mineral classes, or the tooth class lies below 1200 HU.
    """
    v = _tissue_samples(smoothed, max_samples)
    if v.size < 100 or float(v.max()) < TOOTH_MIN_HU:
        raise NoTeethError(
            f"no tooth-dense material in the volume (nothing above {TOOTH_MIN_HU:.0f} HU)"
        )
    hard = min(_otsu(v), HARD_TISSUE_HU)
    h = v[v > hard]
    if h.size < 50 or np.ptp(h) < 1.0:
        raise NoTeethError("no tooth-dense material in the volume (one tissue class only)")
    t0 = _otsu(h)
    lo_mean = float(h[h <= t0].mean())
    hi_mean = float(h[h > t0].mean())
    # refine the split to the deepest valley of the histogram within +-150 HU of it
    bins = np.arange(-500.0, _CLIP[1] + 10.0, 10.0)
    hist, edges = np.histogram(h, bins=bins)
    sm = ndi.gaussian_filter1d(hist.astype(np.float64), 4.0)
    centers = edges[:-1] + 5.0
    win = np.abs(centers - t0) <= 150.0
    value = float(centers[win][int(np.argmin(sm[win]))]) if win.sum() > 2 else t0
    top = h[(h > value) & (h < _CLIP[1])]
    enamel = _otsu(top) if top.size > 50 and np.ptp(top) > 1.0 else value + 800.0
    if value < TOOTH_MIN_HU:
        value = max(value, TOOTH_MIN_HU)
    return Threshold(value, hard, t0, lo_mean, hi_mean, enamel)


def marching_cubes_mm(
    field: np.ndarray, level: float, affine: np.ndarray, offset: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes (Lewiner) with the voxel spacing, vertices in world mm.

    Parameters
    ----------
    field : (I, J, K) float32, bright inside.
    level : iso-value.
    affine : (4, 4) voxel index to world mm of the full volume.
    offset : (3,) index of ``field[0, 0, 0]`` in the full volume (for crops).

    Returns
    -------
    vertices : (n, 3) float64 world mm
    faces : (m, 3) int64, outward (counter-clockwise seen from outside)
    """
    from skimage.measure import marching_cubes

    spacing = np.linalg.norm(affine[:3, :3], axis=0)
    verts, faces, _, _ = marching_cubes(
        field, level=level, spacing=tuple(spacing), method="lewiner", allow_degenerate=False
    )
    rot = affine[:3, :3] / spacing
    off = np.zeros(3) if offset is None else np.asarray(offset, np.float64)
    world = (verts.astype(np.float64) + off * spacing) @ rot.T + affine[:3, 3]
    faces = faces.astype(np.int64)
    if np.linalg.det(rot) < 0:
        faces = faces[:, ::-1]
    if signed_volume(world, faces) < 0:
        faces = faces[:, ::-1]
    return world, faces


def gradient_normals(
    field: np.ndarray, vertices: np.ndarray, affine: np.ndarray, offset: np.ndarray | None = None
) -> np.ndarray:
    """Per-vertex unit normals from the intensity gradient (paper 002 Eq. 1-3).

    The gradient at every voxel is the central difference (Eq. 2) in HU/mm; it is
    interpolated trilinearly at each vertex (Eq. 3), normalised and negated, so it
    points from bright (tooth) to dark, outwards.

    Returns
    -------
    (n, 3) float64 unit normals in the world frame.
    """
    spacing = np.linalg.norm(affine[:3, :3], axis=0)
    grads = np.gradient(field.astype(np.float32), *spacing)
    inv = np.linalg.inv(affine)
    ijk = vertices @ inv[:3, :3].T + inv[:3, 3]
    if offset is not None:
        ijk = ijk - np.asarray(offset, np.float64)
    g = np.stack([ndi.map_coordinates(gc, ijk.T, order=1, mode="nearest") for gc in grads], 1)
    rot = affine[:3, :3] / spacing
    g = -(g.astype(np.float64) @ rot.T)
    norm = np.linalg.norm(g, axis=1, keepdims=True)
    result: np.ndarray = g / np.maximum(norm, 1e-12)
    return result


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Enclosed volume (mm³) by the divergence theorem; positive when faces point outwards."""
    t = vertices[faces]
    return float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0)


def umbrella_matrix(n: int, faces: np.ndarray) -> sp.csr_matrix:
    """(n, n) row-stochastic matrix averaging each vertex's 1-ring L¹(V_i) (Eq. 4-5)."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.concatenate([e, e[:, ::-1]])
    a = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    a.data[:] = 1.0  # duplicate edges count once
    deg = np.asarray(a.sum(axis=1)).ravel()
    return sp.diags(1.0 / np.maximum(deg, 1.0)) @ a


def laplacian_smooth(
    vertices: np.ndarray, faces: np.ndarray, iterations: int = 5, lam: float = 0.5
) -> np.ndarray:
    """Umbrella-operator smoothing V_i <- V_i + lam (U(V_i) - V_i), ``iterations`` times.

    Returns (n, 3) float64 new vertices (the surface shrinks a little each step).
    """
    u = umbrella_matrix(len(vertices), faces)
    v = np.asarray(vertices, np.float64).copy()
    for _ in range(iterations):
        v = v + lam * (u @ v - v)
    return v


def taubin_smooth(
    vertices: np.ndarray,
    faces: np.ndarray,
    iterations: int = 5,
    lam: float = 0.5,
    mu: float = -0.53,
) -> np.ndarray:
    """Taubin lambda|mu smoothing: a shrinking step (lam) then an inflating one (mu < -lam).

    Returns (n, 3) float64 new vertices; the volume stays nearly constant.
    """
    u = umbrella_matrix(len(vertices), faces)
    v = np.asarray(vertices, np.float64).copy()
    for _ in range(iterations):
        v = v + lam * (u @ v - v)
        v = v + mu * (u @ v - v)
    return v


def decimate(
    vertices: np.ndarray, faces: np.ndarray, target_faces: int
) -> tuple[np.ndarray, np.ndarray]:
    """Quadric decimation to about ``target_faces`` faces with fast-simplification.

    Returns the input unchanged when it is already small enough.
    """
    if target_faces <= 0 or len(faces) <= target_faces:
        return vertices, faces
    import fast_simplification

    reduction = 1.0 - target_faces / len(faces)
    v, f = fast_simplification.simplify(
        np.asarray(vertices, np.float32),
        np.asarray(faces, np.int32),
        target_reduction=float(reduction),
    )
    return np.asarray(v, np.float64), np.asarray(f, np.int64)


def vertex_fans(faces: np.ndarray) -> int:
    """Number of face fans around vertices: corners of faces that share an edge at a vertex
    are joined; a vertex-manifold surface has exactly one fan per used vertex.
    """
    from scipy.sparse.csgraph import connected_components

    m = len(faces)
    corner = np.arange(3 * m).reshape(m, 3)
    # directed half-edges (a -> b) of face f with the corner ids of a and b
    a, b = half_edge_ends(faces)
    ca = corner.reshape(-1)
    cb = corner[:, [1, 2, 0]].reshape(-1)
    topo = edge_topology(np.asarray(faces, np.int64), int(faces.max()) + 1)
    order = topo.he_order  # half-edges 3 t + c sorted by edge, stable
    eid = topo.he_edge[order]
    same = np.flatnonzero(eid[1:] == eid[:-1])
    h1, h2 = order[same], order[same + 1]
    # corners at the same vertex across the shared edge
    src, dst = [], []
    for x, y in ((h1, h2),):
        va, vb = a[x], b[x]
        wa = a[y]
        # y's start corner holds vertex wa; match vertex ids
        c_x_a, c_x_b = ca[x], cb[x]
        c_y_a, c_y_b = ca[y], cb[y]
        same_dir = wa == va
        src += [c_x_a, c_x_b]
        dst += [np.where(same_dir, c_y_a, c_y_b), np.where(same_dir, c_y_b, c_y_a)]
        del vb
    src_a = np.concatenate(src)
    dst_a = np.concatenate(dst)
    g = sp.coo_matrix((np.ones(len(src_a)), (src_a, dst_a)), shape=(3 * m, 3 * m))
    n_comp, _ = connected_components(g, directed=False)
    return int(n_comp)


def mesh_checks(vertices: np.ndarray, faces: np.ndarray) -> dict[str, bool | float]:
    """Closed, manifold, outward.

    ``watertight``: every edge has exactly two faces and the winding is consistent;
    ``manifold``: edge-manifold and vertex-manifold (one face fan per vertex);
    ``outward``: positive enclosed volume. Vertices at the same position are merged first.
    """
    import trimesh

    m = trimesh.Trimesh(vertices, faces, process=True)
    f = np.asarray(m.faces, np.int64)
    edges = np.sort(np.asarray(m.edges, np.int64), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    edge_manifold = bool(len(f) > 0 and np.all(counts == 2))
    used = np.unique(f).size
    vertex_manifold = bool(len(f) > 0 and vertex_fans(f) == used)
    return {
        "watertight": bool(m.is_watertight and m.is_winding_consistent),
        "manifold": edge_manifold and vertex_manifold,
        "outward": bool(m.volume > 0),
        "volume_mm3": float(m.volume),
    }


def _aabb_pairs(
    lo: np.ndarray, hi: np.ndarray, groups: np.ndarray | None = None, max_span: int = 4
) -> np.ndarray:
    """(p, 2) int64 unique index pairs i < j of boxes ``lo[i]..hi[i]`` that overlap.

    A uniform grid of cells of the median box size holds every box that spans at most
    ``max_span`` cells along each axis (nearly all faces of a mesh); a pair is reported by
    the one cell that holds the lower corner of the two boxes' overlap, so no pair repeats.
    The few larger boxes (long band or cap faces) are matched through a k-d tree of box
    centres instead of the thousands of cells they would cover. With ``groups``, pairs of
    boxes with the same label >= 0 are left out.
    """
    from scipy.spatial import cKDTree

    size = float(np.median((hi - lo).max(1)))
    size = size if size > 0 else 1.0
    base = lo.min(0)
    c0 = np.floor((lo - base) / size).astype(np.int64)
    c1 = np.floor((hi - base) / size).astype(np.int64)
    span = c1 - c0 + 1
    big = (span > max_span).any(1)
    small = np.flatnonzero(~big)
    dims = c1.max(0) + 2
    out = [_grid_pairs(lo, hi, c0[small], span[small], small, base, size, dims, groups)]
    big_i = np.flatnonzero(big)
    if len(big_i):
        # each large box against the small boxes whose centres lie within the two half
        # diagonals (a k-d tree), and against the other large boxes directly
        cen = (lo + hi) / 2.0
        rad = np.linalg.norm(hi - lo, axis=1) / 2.0
        a_l, b_l = [], []
        if len(small):
            near = cKDTree(cen[small]).query_ball_point(
                cen[big_i], rad[big_i] + rad[small].max() + 1e-9
            )
            cnt = np.fromiter((len(x) for x in near), np.int64, len(big_i))
            if cnt.sum():
                a_l.append(np.repeat(big_i, cnt))
                b_l.append(small[np.concatenate(near).astype(np.int64)])
        bb_a, bb_b = np.triu_indices(len(big_i), 1)
        a_l.append(big_i[bb_a])
        b_l.append(big_i[bb_b])
        a, b = np.concatenate(a_l), np.concatenate(b_l)
        i, j = np.minimum(a, b), np.maximum(a, b)
        ok = np.all((lo[i] <= hi[j]) & (lo[j] <= hi[i]), axis=1)
        if groups is not None:
            ok &= (groups[i] != groups[j]) | (groups[i] < 0)
        out.append(np.stack([i[ok], j[ok]], 1))
    result: np.ndarray = np.concatenate(out).astype(np.int64)
    return result


def _grid_pairs(
    lo: np.ndarray,
    hi: np.ndarray,
    c0: np.ndarray,
    span: np.ndarray,
    ids: np.ndarray,
    base: np.ndarray,
    size: float,
    dims: np.ndarray,
    groups: np.ndarray | None,
) -> np.ndarray:
    """(p, 2) unique overlapping pairs i < j among the boxes ``ids`` entered in a grid."""
    if len(ids) < 2:
        return np.zeros((0, 2), np.int64)
    count = span.prod(1)
    box = np.repeat(np.arange(len(ids)), count)
    # the k-th covered cell of each box
    start = np.repeat(np.cumsum(count) - count, count)
    k = np.arange(len(box)) - start
    sp = span[box]
    cell = c0[box] + np.stack(
        [k % sp[:, 0], (k // sp[:, 0]) % sp[:, 1], k // (sp[:, 0] * sp[:, 1])], 1
    )
    key = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    order = np.argsort(key, kind="stable")
    key, box = key[order], ids[box[order]]
    bounds = np.flatnonzero(np.diff(key)) + 1
    gstart = np.concatenate([[0], bounds])
    gsize = np.diff(np.concatenate([gstart, [len(key)]]))
    # all pairs within each cell: member m with every later member of its cell
    gid = np.repeat(np.arange(len(gstart)), gsize)
    pos = np.arange(len(key)) - gstart[gid]
    later = gsize[gid] - pos - 1
    first = np.repeat(np.arange(len(key)), later)
    off = np.arange(len(first)) - np.repeat(np.cumsum(later) - later, later) + 1
    i, j = box[first], box[first + off]
    pair_key = key[first]
    if groups is not None:
        ok = (groups[i] != groups[j]) | (groups[i] < 0)
        i, j, pair_key = i[ok], j[ok], pair_key[ok]
    ok = np.all((lo[i] <= hi[j]) & (lo[j] <= hi[i]), axis=1)
    i, j, pair_key = i[ok], j[ok], pair_key[ok]
    # report each pair only from the cell of its overlap's lower corner
    corner = np.floor((np.maximum(lo[i], lo[j]) - base) / size).astype(np.int64)
    ck = (corner[:, 0] * dims[1] + corner[:, 1]) * dims[2] + corner[:, 2]
    ok = ck == pair_key
    i, j = i[ok], j[ok]
    result: np.ndarray = np.stack([np.minimum(i, j), np.maximum(i, j)], 1)
    return result


def self_intersections(
    vertices: np.ndarray,
    faces: np.ndarray,
    tol: float = 1e-9,
    return_pairs: bool = False,
    groups: np.ndarray | None = None,
) -> int | np.ndarray:
    """Number of pairs of faces that share no vertex and cross each other
    (with ``return_pairs``: the (p, 2) int64 face index pairs instead).

    Candidate pairs are faces whose bounding boxes overlap (a uniform grid); each is
    tested with Möller's interval test (vectorised):
    each triangle must straddle the other's plane and their intervals on the planes'
    intersection line must overlap. Coplanar pairs are not counted.

    ``groups`` : optional (m,) int labels; two faces with the same label >= 0 are not
    tested against each other (parts already known to be free of crossings, such as the
    crown and the root of a fused tooth); label -1 is tested against every face.
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    none = np.zeros((0, 2), np.int64) if return_pairs else 0
    if len(f) < 2:
        return none
    tri = v[f]
    pairs = _aabb_pairs(tri.min(1), tri.max(1), None if groups is None else np.asarray(groups))
    if len(pairs) == 0:
        return none
    hit = crossing_pairs(v, f, pairs, tol)
    if len(hit) == 0:
        return none
    u = np.unique(hit[:, 0] * len(f) + hit[:, 1])
    if return_pairs:
        return np.stack([u // len(f), u % len(f)], 1)
    return int(u.size)


def crossing_pairs(
    vertices: np.ndarray, faces: np.ndarray, pairs: np.ndarray, tol: float = 1e-9
) -> np.ndarray:
    """The rows of the candidate face pairs ``pairs`` (p, 2) that share no vertex and cross
    (the narrow phase of :func:`self_intersections`: Möller's interval test, vectorised).
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    a, b = pairs[:, 0], pairs[:, 1]
    share = (f[a][:, :, None] == f[b][:, None, :]).any(axis=(1, 2))
    a, b = a[~share], b[~share]
    if len(a) == 0:
        return np.zeros((0, 2), np.int64)
    t1, t2 = v[f[a]], v[f[b]]
    n1 = face_normals(v, f[a], unit=False)
    n2 = face_normals(v, f[b], unit=False)
    d1 = np.einsum("pij,pj->pi", t1 - t2[:, :1], n2)  # T1's vertices against T2's plane
    d2 = np.einsum("pij,pj->pi", t2 - t1[:, :1], n1)
    scale = np.maximum(np.linalg.norm(n1, axis=1), np.linalg.norm(n2, axis=1))[:, None]
    e = tol * scale
    d1 = np.where(np.abs(d1) < e, 0.0, d1)
    d2 = np.where(np.abs(d2) < e, 0.0, d2)
    straddle = ~((d1 > 0).all(1) | (d1 < 0).all(1) | (d2 > 0).all(1) | (d2 < 0).all(1))
    coplanar = (d1 == 0).all(1)
    keep = straddle & ~coplanar
    if not keep.any():
        return np.zeros((0, 2), np.int64)
    t1, t2, d1, d2, n1, n2 = t1[keep], t2[keep], d1[keep], d2[keep], n1[keep], n2[keep]
    direction = np.cross(n1, n2)

    def interval(t: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = np.einsum("pij,pj->pi", t, direction)
        # crossings of the three edges with the plane; an edge crosses when its ends differ in sign
        vals = []
        for i, j in ((0, 1), (1, 2), (2, 0)):
            di, dj = d[:, i], d[:, j]
            cross = di * dj < 0
            with np.errstate(divide="ignore", invalid="ignore"):
                tt = p[:, i] + (p[:, j] - p[:, i]) * di / (di - dj)
            vals.append(np.where(cross, tt, np.nan))
        on = np.where(d == 0, p, np.nan)
        allv = np.concatenate([np.stack(vals, 1), on], axis=1)
        return np.nanmin(allv, 1), np.nanmax(allv, 1)

    with np.errstate(invalid="ignore"):
        lo1, hi1 = interval(t1, d1)
        lo2, hi2 = interval(t2, d2)
    eps = 1e-9 * np.linalg.norm(direction, axis=1) * (1.0 + np.abs(lo1) + np.abs(lo2))
    hit = (np.minimum(hi1, hi2) - np.maximum(lo1, lo2)) > eps
    result: np.ndarray = np.stack([a[keep][hit], b[keep][hit]], 1)
    return result
