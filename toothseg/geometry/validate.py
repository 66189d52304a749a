"""Plausibility checks of an input scan: :func:`validate_scan` rejects input that is
evidently not an open intraoral scan of one jaw in millimetres (units, size, openness,
shape).
"""

from __future__ import annotations

import numpy as np

from toothseg.errors import InvalidMeshError, NotAJawError, UnitMismatchError
from toothseg.geometry.repair import RepairEdges, _given_edges
from toothseg.geometry.topology import EdgeTopology, edge_topology, face_normals, half_edge_ends
from toothseg.types import Mesh

__all__ = [
    "MAX_DIAGONAL_MM",
    "MIN_CURVATURE_BALANCE",
    "MIN_DIAGONAL_MM",
    "MIN_FACES",
    "validate_scan",
]

#: fewest faces an intraoral scan of one jaw can plausibly have
MIN_FACES = 1000
#: smallest bounding-box diagonal (mm) of a plausible jaw scan
MIN_DIAGONAL_MM = 20.0
#: largest bounding-box diagonal (mm) of a plausible jaw scan
MAX_DIAGONAL_MM = 400.0
#: minimum of the positive and negative integrated mean curvature, divided by
#: sqrt(area); smooth shapes (sphere caps, open cylinders, planes) give 0.00,
#: the 120 real training scans 10.6 .. 17 (median 13.0), a grid with gaussian bumps ~3.6
MIN_CURVATURE_BALANCE = 1.0


def _half_edge_vectors(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(3m, 3) float64 vector of half-edge ``3 f + k``: ``v[faces[f, k+1]] - v[faces[f, k]]``."""
    p = vertices[faces]  # (m, 3, 3)
    vectors: np.ndarray = (p[:, [1, 2, 0]] - p).reshape(-1, 3)
    return vectors


def _curvature_balance(
    vertices: np.ndarray,
    faces: np.ndarray,
    e: EdgeTopology | None = None,
    hev: np.ndarray | None = None,
) -> tuple[float, float]:
    """Positive and negative integrated mean curvature, each divided by sqrt(area).

    Uses the edge formula ``integral H dA ~= sum_e theta_e * l_e / 2`` (signed
    dihedral angle ``theta_e``), which is invariant under midpoint subdivision.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    e : EdgeTopology, optional
        Edges of ``faces`` (computed when omitted).
    hev : (3m, 3) float64, optional
        :func:`_half_edge_vectors` of the mesh (computed when omitted).

    Returns
    -------
    (pos, neg) : float, float
        Both >= 0, dimensionless.
    """
    if e is None:
        e = edge_topology(faces, vertices.shape[0])
    if hev is None:
        hev = _half_edge_vectors(vertices, faces)
    a, b, _ = e.half_edge_pairs
    tails, heads = half_edge_ends(faces)
    ok = tails[a] == heads[b]
    a, b = a[ok], b[ok]
    fa, fb = a // 3, b // 3
    n = face_normals(vertices, faces, unit=False)  # (p1 - p0) x (p2 - p0)
    area2 = np.sqrt(np.einsum("ij,ij->i", n, n))
    area = 0.5 * float(area2.sum())
    good = area2 > 0
    n[good] /= area2[good, None]
    na = n[fa]
    cosang = np.clip(np.einsum("ij,ij->i", na, n[fb]), -1.0, 1.0)
    theta = np.arccos(cosang)
    # the half-edge after b in face b runs from u(a) to the vertex opposite the edge
    nb = 3 * fb + (b % 3 + 1) % 3
    side = np.einsum("ij,ij->i", na, hev[nb])
    da = hev[a]
    length = np.sqrt(np.einsum("ij,ij->i", da, da))
    contrib = 0.5 * theta * length * (good[fa] & good[fb])
    scale = np.sqrt(area) if area > 0 else 1.0
    pos = float(contrib[side < 0].sum()) / scale
    neg = float(contrib[side > 0].sum()) / scale
    return pos, neg


def validate_scan(mesh: Mesh, edges: RepairEdges | None = None) -> None:
    """Reject input that is evidently not an open scan of one jaw in millimetres.

    Checks, in order: units (bounding-box diagonal and median edge length),
    size (at least :data:`MIN_FACES` faces), openness (some boundary edge), and
    shape (a jaw has both strongly convex cusps and strongly concave grooves;
    smooth caps, cylinders and planes do not).

    Parameters
    ----------
    mesh : Mesh
    edges : RepairEdges, optional
        :func:`repair_edges` of ``mesh``, to reuse (also in :func:`repair_topology`).

    Raises
    ------
    UnitMismatchError
        The scan looks like metres, centimetres / inches or micrometres.
    NotAJawError
        Too small, too few faces, closed, or lacking the curvature of a jaw.
    InvalidMeshError
        The mesh has no faces.
    """
    v = np.asarray(mesh.vertices, np.float64)
    f = np.asarray(mesh.faces, np.int64)
    if f.shape[0] == 0 or v.shape[0] == 0:
        raise InvalidMeshError("mesh has no faces")
    used = v[np.bincount(f.ravel(), minlength=v.shape[0]) > 0]
    diag = float(np.linalg.norm(used.max(axis=0) - used.min(axis=0)))
    # median over half-edges (interior edges counted twice: same median for a scan)
    hev = _half_edge_vectors(v, f)
    elen = np.sqrt(np.einsum("ij,ij->i", hev, hev))
    pos_len = elen[elen > 0]
    med_edge = float(np.median(pos_len)) if pos_len.size else 0.0
    if diag == 0.0 or med_edge == 0.0:
        raise InvalidMeshError(
            "mesh is degenerate: all its faces have zero size (every vertex at one point "
            "or every edge of zero length)"
        )
    if diag < 1.0:
        raise UnitMismatchError(
            f"scan is {diag:.3g} units across, a jaw is ~40-90 mm: "
            "looks like metres, multiply by 1000"
        )
    if diag < MIN_DIAGONAL_MM:
        if med_edge < 0.2:
            raise UnitMismatchError(
                f"scan is {diag:.3g} units across with {med_edge:.3g}-unit edges, a jaw is "
                "~40-90 mm with 0.1-1.5 mm edges: looks like inches (multiply by 25.4) "
                "or centimetres (multiply by 10)"
            )
        raise NotAJawError(
            f"surface is only {diag:.3g} mm across; an intraoral scan of one jaw is ~40-90 mm"
        )
    if diag > MAX_DIAGONAL_MM:
        raise UnitMismatchError(
            f"scan is {diag:.4g} units across, a jaw is ~40-90 mm: looks like micrometres "
            "(divide by 1000) or another unit smaller than a millimetre"
        )
    if f.shape[0] < MIN_FACES:
        raise NotAJawError(
            f"surface has only {f.shape[0]} faces; an intraoral scan of one jaw has at "
            f"least {MIN_FACES}"
        )
    e = _given_edges(edges, f, v.shape[0]) or edge_topology(f, v.shape[0])
    if not (e.count == 1).any():
        raise NotAJawError("closed surface without boundary, expected an open scan of one jaw")
    pos, neg = _curvature_balance(v, f, e, hev)
    if min(pos, neg) < MIN_CURVATURE_BALANCE:
        raise NotAJawError(
            "surface lacks the convex cusps and concave grooves of teeth "
            f"(curvature balance {min(pos, neg):.2f} < {MIN_CURVATURE_BALANCE}); "
            "expected an intraoral scan of one jaw"
        )
