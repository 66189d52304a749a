"""Label transfers between vertices and faces (the two directions, each written once).

* :func:`face_labels_from_vertex_labels`: paper 000 §4.2, Eq. 14, majority of the three
  corners, tooth wins a three-way tie;
* :func:`vertex_labels_from_face_labels`: the Teeth3DS rule, majority of the incident
  faces, tooth wins a tie;
* :func:`propagate_labels`: labels of the repaired working copy back to every input vertex.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from toothseg.errors import InvalidMeshError
from toothseg.types import Mesh, WorkMesh

__all__ = ["face_labels_from_vertex_labels", "propagate_labels", "vertex_labels_from_face_labels"]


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
