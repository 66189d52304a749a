"""Back-projection of the image-space instance mask onto the mesh vertices (paper 000 §3.3).

Every pixel that shows a face votes for that face's three vertices (optionally
weighted by its barycentric coordinates); a vertex takes the instance with the
largest vote.  Vertices that received no vote (their faces are smaller than a
pixel) take the label of their labelled neighbours by iterative sparse label
spreading over the mesh graph.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp

from toothseg.errors import InvalidMeshError

__all__ = ["image_to_faces", "propagate_over_mesh", "propagate_over_graph"]


def propagate_over_graph(
    labels: np.ndarray, known: np.ndarray, adjacency: sp.spmatrix
) -> np.ndarray:
    """Fill unknown node labels from their labelled neighbours in a graph.

    Each round, every unknown node with at least one known neighbour takes the
    most frequent label among its known neighbours (ties: the smallest label).
    Rounds repeat until nothing changes; nodes of components without any known
    node stay 0.

    Parameters
    ----------
    labels : (n,) int
    known : (n,) bool
    adjacency : (n, n) sparse
        Symmetric; only the pattern is used.

    Returns
    -------
    (n,) int32
    """
    lab = np.asarray(labels).astype(np.int64).copy()
    kn = np.asarray(known, dtype=bool).copy()
    n = lab.shape[0]
    adj = sp.csr_matrix(adjacency, dtype=np.float64)
    adj.data[:] = 1.0
    lab[~kn] = 0
    uniq = np.unique(lab[kn]) if kn.any() else np.zeros(1, np.int64)
    while not kn.all():
        # one-hot of known labels, (n, c); votes of neighbours per label
        code = np.searchsorted(uniq, lab)
        onehot = sp.csr_matrix(
            (np.ones(int(kn.sum())), (np.flatnonzero(kn), code[kn])), shape=(n, len(uniq))
        )
        votes = (adj @ onehot).tocsr()
        got = np.asarray(votes.sum(axis=1)).ravel() > 0
        new = got & ~kn
        if not new.any():
            break
        sub = votes[np.flatnonzero(new)].toarray()
        lab[new] = uniq[np.argmax(sub, axis=1)]
        kn[new] = True
    return lab.astype(np.int32)


def propagate_over_mesh(labels: np.ndarray, known: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Fill unknown vertex labels from their labelled mesh neighbours.

    :func:`propagate_over_graph` on the vertex graph of the mesh edges.

    Parameters
    ----------
    labels : (n,) int
    known : (n,) bool
    faces : (m, 3) int64

    Returns
    -------
    (n,) int32
    """
    n = np.asarray(labels).shape[0]
    f = np.asarray(faces, dtype=np.int64)
    i = np.concatenate([f[:, 0], f[:, 1], f[:, 2], f[:, 1], f[:, 2], f[:, 0]])
    j = np.concatenate([f[:, 1], f[:, 2], f[:, 0], f[:, 0], f[:, 1], f[:, 2]])
    adj = sp.csr_matrix((np.ones(len(i), np.int8), (i, j)), shape=(n, n))
    return propagate_over_graph(labels, known, adj)


def _check_image(
    instances_img: np.ndarray, pix2face: np.ndarray, faces: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    img = np.asarray(instances_img)
    p2f = np.asarray(pix2face)
    f = np.asarray(faces)
    if img.ndim != 2:
        raise ValueError(f"instances_img must be 2-D (H, W), got shape {img.shape}")
    if p2f.shape != img.shape:
        raise ValueError(f"pix2face shape {p2f.shape} differs from instances_img shape {img.shape}")
    if not np.issubdtype(img.dtype, np.integer) or not np.issubdtype(p2f.dtype, np.integer):
        raise ValueError("instances_img and pix2face must be integer arrays")
    if img.size and img.min() < 0:
        raise ValueError("instances_img must be >= 0 (0 = background)")
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0:
        raise InvalidMeshError(f"faces must have shape (m, 3) with m > 0, got {f.shape}")
    m = f.shape[0]
    if p2f.size and (p2f.min() < -1 or p2f.max() >= m):
        raise ValueError(f"pix2face values must lie in [-1, {m - 1}]")
    return img, p2f, f


def image_to_faces(
    instances_img: np.ndarray, pix2face: np.ndarray, faces: np.ndarray, graph: Any = None
) -> np.ndarray:
    """Per-face instance from an image-space instance mask.

    Every pixel votes for the face it shows; a face takes the instance with the
    most votes (ties: the smaller instance).  Faces seen by no pixel (smaller
    than a pixel) take the majority label of their edge-adjacent faces, iterated
    (:func:`propagate_over_graph` on the dual graph); a component without any
    vote is gum.

    Parameters
    ----------
    instances_img : (H, W) int
        Instance per pixel, 0 = background (gum).
    pix2face : (H, W) int64
        Face shown by each pixel, -1 where no face.
    faces : (m, 3) int64
    graph : toothseg.auto.refine.DualGraph, optional
        The mesh's dual graph when the caller has it (saves recomputing the edges).

    Returns
    -------
    (m,) int32
    """
    img, p2f, f = _check_image(instances_img, pix2face, faces)
    m = f.shape[0]
    valid = p2f.ravel() >= 0
    pf = p2f.ravel()[valid].astype(np.int64)
    pl = img.ravel()[valid].astype(np.int64)
    lab = np.zeros(m, np.int64)
    known = np.zeros(m, bool)
    if len(pf):
        uniq, code = np.unique(pl, return_inverse=True)
        c = len(uniq)
        votes = np.bincount(pf * c + code.reshape(-1), minlength=m * c).reshape(m, c)
        known = votes.sum(axis=1) > 0
        lab[known] = uniq[np.argmax(votes[known], axis=1)]
    if known.all():
        return lab.astype(np.int32)
    if graph is None:
        from toothseg.geometry.topology import mesh_edges

        _, ef = mesh_edges(f)
        ef = ef[(ef[:, 1] >= 0) & (ef[:, 0] != ef[:, 1])]
        fa, fb = ef[:, 0], ef[:, 1]
    else:
        fa, fb = graph.fa, graph.fb  # the same interior, non-degenerate arcs
    adj = sp.csr_matrix(
        (np.ones(2 * len(fa), np.int8), (np.r_[fa, fb], np.r_[fb, fa])),
        shape=(m, m),
    )
    return propagate_over_graph(lab, known, adj)
