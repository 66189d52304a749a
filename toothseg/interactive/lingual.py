"""Lingual refinement and the implicit cut of the interactive partition (paper 001 §3.3, §4.4).

On models whose lingual side is flat and its tooth boundary indistinct, the part
of the loop that faces the lingual background (``α_p = n_p · n_avg`` above a
threshold, ``n_avg`` the mean normal of the lingual BS points) is replaced by a
degree-2 NURBS curve in the plane through that part's two ends and a lingual BS
point; the curve passes through the part's apex projected onto the plane.

The tooth is then cut off with an implicit field: the signed distance of each
nearby vertex to the boundary curve (sign from the curve's tangent and the
surface normal), so the boundary need not run along mesh edges; a flood fill
from the feature points inside the negative band gives the tooth's vertices.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["refine_lingual_boundary", "implicit_cut", "planar_nurbs", "LINGUAL_ALPHA"]

#: a loop point is lingual when its normal is this close to the lingual BS normals
LINGUAL_ALPHA = 0.5


def planar_nurbs(e0: np.ndarray, apex: np.ndarray, e1: np.ndarray, n: int) -> np.ndarray:
    """(n, 3) samples of the degree-2 NURBS (unit weights) from ``e0`` to ``e1`` through ``apex``.

    The middle control point is ``2 apex - (e0 + e1) / 2`` so the curve passes
    through ``apex`` at its parameter midpoint; all of it lies in the plane of the
    three points.
    """
    q = 2.0 * np.asarray(apex) - 0.5 * (np.asarray(e0) + np.asarray(e1))
    s = np.linspace(0.0, 1.0, max(int(n), 2))[:, None]
    return np.asarray((1 - s) ** 2 * e0 + 2 * s * (1 - s) * q + s * s * e1)


def _longest_run(mask: np.ndarray) -> tuple[int, int] | None:
    """(start, length) of the longest cyclic run of True, or None."""
    k = len(mask)
    if k == 0 or not mask.any() or mask.all():
        return None
    shift = int(np.flatnonzero(~mask)[0])
    m = np.roll(mask, -shift)
    best = (0, 0)
    i = 0
    while i < k:
        if m[i]:
            j = i
            while j < k and m[j]:
                j += 1
            if j - i > best[1]:
                best = (i, j - i)
            i = j
        else:
            i += 1
    if best[1] == 0:
        return None
    return (best[0] + shift) % k, best[1]


def implicit_cut(
    vloc: np.ndarray,
    normals: np.ndarray,
    lm: Any,
    boundary: np.ndarray,
    seeds: np.ndarray,
    band: float,
    guess: np.ndarray,
) -> np.ndarray | None:
    """Tooth vertices from the signed distance to a closed boundary curve.

    Parameters
    ----------
    vloc : (r, 3) float64
        Local vertex positions.
    normals : (r, 3) float64
    lm : toothseg.interactive.isoloops.LocalMesh
    boundary : (k, 3) float64
        Closed curve (first point not repeated); it may leave the surface.
    seeds : (s,) int64
        Local ids inside the tooth.
    band : float
        Vertices closer than this to the curve take the sign of the field.
    guess : (r,) bool
        A previous tooth, used to orient the curve.

    Returns
    -------
    (r,) bool or None
        None when the cut leaks to the rim (the curve does not close on the surface).
    """
    k = len(boundary)
    if k < 4:
        return None
    dense = []
    tang = []
    for i in range(k):  # k is the loop length (hundreds), not the mesh size
        a, b = boundary[i], boundary[(i + 1) % k]
        m = max(int(np.ceil(np.linalg.norm(b - a) / (0.25 * band))), 1)
        s = np.linspace(0.0, 1.0, m, endpoint=False)[:, None]
        dense.append(a + s * (b - a))
        t = b - a
        tang.append(np.repeat((t / max(float(np.linalg.norm(t)), 1e-12))[None], m, axis=0))
    pts = np.concatenate(dense)
    tg = np.concatenate(tang)
    dist, idx = cKDTree(pts).query(vloc)
    near = dist < band
    side = np.einsum("ij,ij->i", vloc - pts[idx], np.cross(normals, tg[idx]))
    # orient: the guessed tooth should be on the positive side
    ref = near & guess
    if ref.any() and float(np.median(side[ref])) < 0:
        side = -side
    barrier = near & (side <= 0)
    free = ~barrier
    lab = lm.components(free)
    top = seeds[free[seeds]]
    if top.size == 0:
        return None
    comp = np.bincount(lab[top][lab[top] >= 0]).argmax()
    member = lab == comp
    if (member & lm.rim).any():
        return None
    return np.asarray(member | (near & (side > 0) & np.isin(lab, np.array([int(comp), -1]))))


def refine_lingual_boundary(
    ctx: Any,
    lm: Any,
    vloc: np.ndarray,
    member: np.ndarray,
    boundary: np.ndarray,
    lingual_bs: np.ndarray,
    seeds: np.ndarray,
) -> tuple[np.ndarray, np.ndarray] | None:
    """Replace the lingual part of the loop by a planar NURBS and cut with the implicit field.

    Parameters
    ----------
    ctx : PartitionContext
    lm : LocalMesh
    vloc : (r, 3) float64
    member : (r,) bool
        The tooth so far.
    boundary : (k, 3) float64
        Its ordered boundary.
    lingual_bs : (b,) int64
        Working ids of the lingual background points.
    seeds : (s,) int64
        Local ids of the feature points.

    Returns
    -------
    (boundary, member) or None
        None when there is no lingual part to replace or the new curve does not
        close a region (the unrefined result stands).
    """
    if lingual_bs.size == 0 or len(boundary) < 8:
        return None
    n_avg = ctx.normals[lingual_bs].mean(axis=0)
    if np.linalg.norm(n_avg) < 1e-9:
        return None
    n_avg = n_avg / np.linalg.norm(n_avg)
    _, near = cKDTree(vloc).query(boundary)
    normals = ctx.normals[lm.ids]
    alpha = normals[near] @ n_avg
    run = _longest_run(alpha > LINGUAL_ALPHA)
    k = len(boundary)
    if run is None or run[1] < 3 or run[1] > 0.8 * k:
        return None
    start, length = run
    i0, i1 = (start - 1) % k, (start + length) % k
    e0, e1 = boundary[i0], boundary[i1]
    b = ctx.vertices[lingual_bs]
    mid = boundary[(start + length // 2) % k]
    bp = b[np.argmin(np.linalg.norm(b - mid, axis=1))]
    pn = np.cross(e1 - e0, bp - e0)
    if np.linalg.norm(pn) < 1e-9:
        return None
    pn = pn / np.linalg.norm(pn)
    run_pts = boundary[(start + np.arange(length)) % k]
    proj = run_pts - np.outer((run_pts - e0) @ pn, pn)
    chord = (e1 - e0) / max(float(np.linalg.norm(e1 - e0)), 1e-12)
    off = proj - e0 - np.outer((proj - e0) @ chord, chord)
    apex = proj[np.argmax(np.linalg.norm(off, axis=1))]
    curve = planar_nurbs(e0, apex, e1, length + 2)[1:-1]
    new = np.concatenate([curve, boundary[(i1 + np.arange(k - length)) % k]])
    gap = float(cKDTree(vloc).query(curve)[0].max())
    band = max(1.5 * ctx.median_edge, 1.2 * gap + ctx.median_edge)
    cut = implicit_cut(vloc, normals, lm, new, seeds, band, member)
    if cut is None or not cut.any():
        return None
    return new, cut
