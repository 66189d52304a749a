"""Label transfers between vertices and faces (the two directions, each written once).

* :func:`face_labels_from_vertex_labels`: paper 000 §4.2, Eq. 14, majority of the three
  corners, tooth wins a three-way tie;
* :func:`vertex_labels_from_face_labels`: the Teeth3DS rule, majority of the incident
  faces, tooth wins a tie;
* :func:`propagate_labels`: labels of the repaired working copy back to every input vertex;
* :func:`closest_faces`: the face of another tessellation of the same surface that each point
  lies on, for carrying face labels exactly between tessellations that do not nest.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from toothseg.errors import InvalidMeshError
from toothseg.types import Mesh, WorkMesh

__all__ = [
    "closest_faces",
    "face_labels_from_vertex_labels",
    "propagate_labels",
    "vertex_labels_from_face_labels",
]


def face_labels_from_vertex_labels(faces: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Per-face label by majority vote of its three vertices (paper 000 §4.2, Eq. 14).

    If two or three vertex labels agree, the face takes that label.  If all three
    differ, the face takes the first (in the face's vertex order) non-gum label, i.e.
    "tooth wins"; this case only occurs at junctions of three regions.

    Parameters
    ----------
    faces : (m, 3) int64
    labels : (n,) int
        Label per vertex, 0 = gum.

    Returns
    -------
    (m,) int32
    """
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3:
        raise InvalidMeshError(f"faces must have shape (m, 3), got {f.shape}")
    lab = np.asarray(labels)
    if lab.ndim != 1:
        raise ValueError(f"labels must be one-dimensional, got shape {lab.shape}")
    if f.size and (f.min() < 0 or f.max() >= lab.shape[0]):
        raise InvalidMeshError(f"face indices must lie in [0, {lab.shape[0] - 1}]")
    fl = lab[f]
    a, b, c = fl[:, 0], fl[:, 1], fl[:, 2]
    all_diff_pick = np.where(a != 0, a, b)  # b != 0 when a == 0 and all three differ
    out: np.ndarray = np.where((a == b) | (a == c), a, np.where(b == c, b, all_diff_pick)).astype(
        np.int32
    )
    return out


def vertex_labels_from_face_labels(
    faces: np.ndarray, face_labels: np.ndarray, n_vertices: int
) -> np.ndarray:
    """Vertex labels from face labels (the Teeth3DS rule).

    Every vertex takes the label held by most of its incident faces; on a tie a
    tooth (non-zero label) wins over gum, and between teeth the larger label wins
    (as :func:`toothseg.eval.synthetic.vertex_labels_from_faces`).  Vertices in no face
    get 0.  Sparse: only the ``3 m`` (vertex, label) incidences are counted.

    Parameters
    ----------
    faces : (m, 3) int64
    face_labels : (m,) int
        Non-negative labels, 0 = gum.
    n_vertices : int

    Returns
    -------
    (n_vertices,) int32
    """
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3:
        raise InvalidMeshError(f"faces must have shape (m, 3), got {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        raise InvalidMeshError(f"faces must be integer indices, got dtype {f.dtype}")
    n = int(n_vertices)
    if f.size and (f.min() < 0 or f.max() >= n):
        raise InvalidMeshError(f"face indices must lie in [0, {n - 1}]")
    fl = np.asarray(face_labels)
    if fl.shape != (f.shape[0],):
        raise ValueError(f"face_labels must have shape ({f.shape[0]},), got {fl.shape}")
    if fl.size and not np.issubdtype(fl.dtype, np.integer):
        raise ValueError(f"face_labels must be integers, got dtype {fl.dtype}")
    if fl.size and fl.min() < 0:
        raise ValueError("face_labels must be >= 0 (0 = gum)")
    out = np.zeros(n, np.int32)
    if f.size == 0:
        return out
    uniq, code = np.unique(fl.astype(np.int64), return_inverse=True)
    kk = len(uniq)
    key = f.astype(np.int64).ravel() * kk + np.repeat(code.reshape(-1), 3)
    ukey, cnt = np.unique(key, return_counts=True)
    vv, cc = ukey // kk, ukey % kk
    # per vertex the most frequent label; ties -> larger code (0 = gum is the smallest)
    order = np.lexsort((cc, cnt, vv))
    vs = vv[order]
    last = np.ones(len(vs), bool)
    last[:-1] = vs[1:] != vs[:-1]
    out[vs[last]] = uniq[cc[order][last]]
    return out


def propagate_labels(mesh: Mesh, work: WorkMesh, work_labels: np.ndarray) -> np.ndarray:
    """Label every original vertex from labels of the working mesh.

    Parameters
    ----------
    mesh : Mesh
        The original mesh (``n`` vertices).
    work : WorkMesh
        Working copy with ``k`` vertices.
    work_labels : (k,) int
        Label per working vertex.

    Returns
    -------
    (n,) int32
        Working vertices give their label to their original vertex; original
        vertices in ``work.trimmed_vertices`` get 0 (this wins over a working
        label); every other original vertex (stray islands, removed
        non-manifold parts, unreferenced or merged duplicates) takes the label
        of the nearest labelled original vertex.
    """
    work_labels = np.asarray(work_labels)
    k = work.vertex_map.shape[0]
    if work_labels.shape != (k,):
        raise InvalidMeshError(f"work_labels must have shape ({k},), got {work_labels.shape}")
    n = mesh.n_vertices
    labels = np.zeros(n, np.int32)
    known = np.zeros(n, bool)
    vm = np.asarray(work.vertex_map, np.int64)
    ok = vm >= 0
    labels[vm[ok]] = work_labels[ok]
    known[vm[ok]] = True
    tv = np.asarray(work.trimmed_vertices, np.int64)
    labels[tv] = 0
    known[tv] = True
    rest = np.flatnonzero(~known)
    if rest.size and known.any():
        src = np.flatnonzero(known)
        _, nn = cKDTree(mesh.vertices[src]).query(mesh.vertices[rest])
        labels[rest] = labels[src[nn]]
    return labels


def closest_faces(
    vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, k: int = 32, chunk: int = 262144
) -> np.ndarray:
    """The face of a mesh nearest to each point, by the exact point-triangle distance.

    The nearest face *centroid* is not the face a point lies on: next to a long or
    large face it is often a smaller neighbour's, so labels carried by centroid come
    out ragged along their boundaries (0.8-1 % of the faces of a 256k-face remesh of a
    16k-face scan, 0.04-0.06 mm of DCD).  Here the faces with the ``k`` nearest
    centroids are candidates and the one at the smallest distance
    (``trimesh.triangles.closest_point``) wins.  The answer is certain when that
    distance is at most ``d_k - r``, where ``d_k`` is the k-th candidate's centroid
    distance and ``r`` the largest distance of any face's corner from its centroid
    (no face left out can come nearer); points without that certificate are searched
    again with 4 ``k`` candidates, up to 256.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int
    points : (p, 3) float64
    k : int
        Candidates per point in the first round (clipped to ``m``).
    chunk : int
        Points per batch (memory ~ 200 bytes x candidates x ``chunk``).

    Returns
    -------
    (p,) int64
        Index into ``faces``.
    """
    import trimesh

    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise ValueError(f"faces must have shape (m, 3) with m > 0, got {f.shape}")
    tri = v[f]
    cen = tri.mean(axis=1)
    radius = float(np.sqrt(((tri - cen[:, None, :]) ** 2).sum(axis=2).max()))
    tree = cKDTree(cen)
    out = np.empty(len(pts), np.int64)
    todo = np.arange(len(pts))
    kk = int(max(k, 1))
    while todo.size:
        kk = min(kk, len(f))
        dk, cand = tree.query(pts[todo], k=kk, workers=-1)
        dk = np.asarray(dk).reshape(len(todo), kk)
        cand = np.asarray(cand, np.int64).reshape(len(todo), kk)
        best = np.empty(len(todo))
        for a in range(0, len(todo), max(chunk // kk, 1)):
            b = min(a + max(chunk // kk, 1), len(todo))
            c = cand[a:b]
            q = np.repeat(pts[todo[a:b]], kk, axis=0)
            near = trimesh.triangles.closest_point(tri[c.reshape(-1)], q)
            d = np.sqrt(np.einsum("ij,ij->i", near - q, near - q)).reshape(-1, kk)
            j = d.argmin(axis=1)
            out[todo[a:b]] = c[np.arange(len(c)), j]
            best[a:b] = d[np.arange(len(c)), j]
        if kk >= min(256, len(f)):
            break
        todo = todo[best > dk[:, -1] - radius]
        kk *= 4
    return out
