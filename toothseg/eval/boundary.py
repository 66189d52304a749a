"""Boundary measures of a tooth segmentation: the cut (mesh edges between differently
labelled faces) and the Directional Cut Discrepancy between two cuts (Chen, Golovinskiy &
Funkhouser 2009, "A Benchmark for 3D Mesh Segmentation"), in millimetres, symmetrised.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from toothseg.errors import ToothSegError
from toothseg.eval.inputs import _as_face_labels, _check_mesh

__all__ = ["cut_edges", "dcd"]


def cut_edges(faces: np.ndarray, face_labels: np.ndarray) -> np.ndarray:
    """Mesh edges whose incident faces do not all carry the same label.

    Parameters
    ----------
    faces : (m, 3) int64
    face_labels : (m,) int

    Returns
    -------
    (c, 2) int64
        Vertex pairs (sorted within the row) of the cut edges.  Border edges
        (one incident face) are never cut edges.
    """
    f = np.asarray(faces, dtype=np.int64)
    lab = np.asarray(face_labels, dtype=np.int64)
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    el = np.tile(lab, 3)
    uniq, inv = np.unique(e, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    lo = np.full(len(uniq), np.iinfo(np.int64).max)
    hi = np.full(len(uniq), np.iinfo(np.int64).min)
    np.minimum.at(lo, inv, el)
    np.maximum.at(hi, inv, el)
    result: np.ndarray = uniq[lo != hi]
    return result


def _sample_edges(
    v: np.ndarray, edges: np.ndarray, step: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points spaced at most ``step`` apart along the edges, with their length weights."""
    a, b = v[edges[:, 0]], v[edges[:, 1]]
    length = np.linalg.norm(b - a, axis=1)
    k = np.maximum(1, np.ceil(length / step).astype(np.int64))
    owner = np.repeat(np.arange(len(edges)), k)
    start = np.cumsum(k) - k
    j = np.arange(owner.size) - start[owner]
    t = (j + 0.5) / k[owner]
    pts = a[owner] + t[:, None] * (b - a)[owner]
    w = (length / k)[owner]
    return pts, w, owner


def _directional_cut_discrepancy(
    v: np.ndarray, e_from: np.ndarray, e_to: np.ndarray, step: float
) -> float:
    pts, w, _ = _sample_edges(v, e_from, step)
    tpts, _, towner = _sample_edges(v, e_to, step)
    tree = cKDTree(tpts)
    kq = min(4, len(tpts))
    _, idx = tree.query(pts, k=kq)
    idx = np.asarray(idx).reshape(len(pts), kq)
    # exact distance to the segments owning the nearest samples
    seg = e_to[towner[idx]]  # (p, k, 2)
    a, b = v[seg[..., 0]], v[seg[..., 1]]
    ab = b - a
    denom = np.maximum(np.einsum("pkc,pkc->pk", ab, ab), 1e-30)
    t = np.clip(np.einsum("pkc,pkc->pk", pts[:, None, :] - a, ab) / denom, 0.0, 1.0)
    d = np.linalg.norm(a + t[..., None] * ab - pts[:, None, :], axis=2).min(axis=1)
    return float(np.sum(w * d) / np.sum(w))


def dcd(
    vertices: np.ndarray,
    faces: np.ndarray,
    true_labels: np.ndarray,
    pred_labels: np.ndarray,
    *,
    true_on: str = "auto",
    pred_on: str = "auto",
    step: float = 0.05,
    directions: bool = False,
) -> float | tuple[float, float, float]:
    """Directional Cut Discrepancy in mm, averaged over both directions.

    The cut of a segmentation is the set of mesh edges between differently labelled
    faces.  ``DCD(S1 => S2)`` is the length-weighted mean, over points on the cut of
    S1, of the distance to the nearest point of the cut of S2 (Chen et al. 2009).
    Points are sampled along the cut edges at most ``step`` mm apart; the distance is
    the **Euclidean** distance to the nearest cut segment of the other segmentation
    (a lower bound of the geodesic distance, equal to it on flat patches and within a
    few per cent for the sub-millimetre offsets that matter here).  The result is
    *not* normalised by the mesh radius, so it is in mm as in paper 000.

    Edge cases: if neither segmentation has a cut the result is 0.0; if only one has a
    cut, the discrepancy is undefined and ``inf`` is returned.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    true_labels, pred_labels : (m,) or (n,) int
        Per face or per vertex (converted by majority vote).
    true_on, pred_on : {"auto", "faces", "vertices"}
    step : float
        Sampling step along cut edges in mm.
    directions : bool
        Also return the two directional values ``(mean, true=>pred, pred=>true)``.

    Returns
    -------
    float, or (float, float, float) when ``directions`` is true.
    """
    v, f = _check_mesh(vertices, faces)
    if not step > 0:
        raise ToothSegError(f"step must be positive, got {step}")
    t = _as_face_labels(f, v.shape[0], true_labels, "true_labels", true_on)
    p = _as_face_labels(f, v.shape[0], pred_labels, "pred_labels", pred_on)
    res = _dcd_all(v, f, t, p, step)
    return res if directions else res[0]


def _dcd_all(
    v: np.ndarray, f: np.ndarray, t: np.ndarray, p: np.ndarray, step: float
) -> tuple[float, float, float]:
    et, ep = cut_edges(f, t), cut_edges(f, p)
    if len(et) == 0 and len(ep) == 0:
        tp = pt = 0.0
    elif len(et) == 0 or len(ep) == 0:
        tp = pt = float("inf")
    else:
        tp = _directional_cut_discrepancy(v, et, ep, step)
        pt = _directional_cut_discrepancy(v, ep, et, step)
    return 0.5 * (tp + pt), tp, pt
