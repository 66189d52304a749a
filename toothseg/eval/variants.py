"""Scans at other resolutions and noise levels, with their labels kept (evaluation, tests).

Clinics send scans at the scanner's own resolution (100k-500k faces, 0.1-0.3 mm
edges, 5-20 µm of noise), while the labelled scans we have were downsampled to 16k
faces.  These functions make the labelled scans finer, noisier and differently
tessellated, and carry the per-face truth through every step, so that the pipeline
can be measured on what clinics send.

Methods (:data:`METHODS`)
-------------------------
``"loop"``
    Loop subdivision (``trimesh.remesh.subdivide_loop``): smooth, every child face
    takes its parent's label.  The truth boundary stays on the parent's edges.
``"midpoint"``
    Midpoint subdivision, then Taubin smoothing (``trimesh.smoothing.filter_taubin``,
    which does not shrink): a different vertex placement, same nesting.
``"remesh"``
    Midpoint subdivision one level finer than asked, then quadric decimation
    (``fast_simplification``) down to the target: a tessellation that does not nest in
    the original at all.  Each new face takes the label of the original face its centroid
    lies on (:func:`toothseg.geometry.labels.closest_faces`), so the truth boundary is the
    original one, resampled.  (Until 24 Dec 2026 it took the label of the original face
    with the nearest *centroid*, which left 0.8-1 % of the faces of a 256k-face remesh
    on the wrong side: a ragged truth that cost the remesh rows 0.04-0.06 mm of DCD.)

Noise is isotropic Gaussian per vertex coordinate, ``sigma_um`` micrometres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["METHODS", "Variant", "make_variant", "subdivide_labelled", "add_noise"]

METHODS = ("loop", "midpoint", "remesh")


@dataclass
class Variant:
    """A labelled scan made finer and/or noisier.

    Attributes
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    face_labels : (m,) int32
        Truth per face (FDI, 0 = gum), carried from the source.
    method : str
    sigma_um : float
        Noise added (micrometres, per coordinate).
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_labels: np.ndarray
    method: str
    sigma_um: float

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])


def _levels_for(n_faces: int, target_faces: int) -> int:
    """Subdivision levels (each x4) that bring ``n_faces`` closest to ``target_faces``."""
    if target_faces <= n_faces:
        return 0
    return max(0, int(round(np.log(target_faces / n_faces) / np.log(4.0))))


def _midpoint(
    v: np.ndarray, f: np.ndarray, levels: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Midpoint subdivision; returns vertices, faces and each new face's source face."""
    import trimesh

    parent = np.arange(len(f))
    for _ in range(levels):
        v, f, idx = trimesh.remesh.subdivide(v, f, return_index=True)
        child_parent = np.empty(len(f), np.int64)
        for src, kids in idx.items():  # dict: old face -> its 4 new faces
            child_parent[kids] = src
        parent = parent[child_parent]
    return np.asarray(v, np.float64), np.asarray(f, np.int64), parent


def subdivide_labelled(
    vertices: np.ndarray,
    faces: np.ndarray,
    face_labels: np.ndarray,
    target_faces: int,
    method: str = "loop",
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Make a labelled mesh finer by ``method`` (see module docstring).

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int
    face_labels : (m,) int
    target_faces : int
        Wanted face count (subdivision reaches the nearest power-of-4 multiple;
        ``"remesh"`` reaches it to within a few per cent).
    method : {"loop", "midpoint", "remesh"}
    seed : int
        Unused by the deterministic methods; kept for a uniform signature.

    Returns
    -------
    vertices : (n', 3) float64
    faces : (m', 3) int64
    face_labels : (m',) int32
    """
    import trimesh

    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    lab = np.asarray(face_labels)
    if lab.shape != (len(f),):
        raise ValueError(f"face_labels must have shape ({len(f)},), got {lab.shape}")
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    # faces at edges shared by more than two faces (a few in some real scans) would make
    # trimesh's Loop subdivision split and reorder the mesh: drop them, with their labels
    from toothseg.geometry.topology import edge_topology

    topo = edge_topology(f, len(v))
    bad = (topo.count[topo.he_edge] > 2).reshape(-1, 3).any(axis=1)
    if bad.any():
        f, lab = f[~bad], lab[~bad]
    used, inv = np.unique(f, return_inverse=True)  # unreferenced vertices break Loop's weights
    v, f = v[used], inv.reshape(-1, 3)
    levels = _levels_for(len(f), target_faces)
    if method == "loop":
        out_v, out_f = v, f
        parent = np.arange(len(f))
        for _ in range(levels):
            # subdivide_loop orders the 4 children of face i as 4i..4i+3 (checked in tests)
            out_v, out_f = trimesh.remesh.subdivide_loop(out_v, out_f, iterations=1)
            if len(out_f) != 4 * len(parent):
                raise ValueError("Loop subdivision did not split every face in four")
            parent = np.repeat(parent, 4)
        return (
            np.asarray(out_v, np.float64),
            np.asarray(out_f, np.int64),
            lab[parent].astype(np.int32),
        )
    if method == "midpoint":
        out_v, out_f, parent = _midpoint(v, f, levels)
        mesh = trimesh.Trimesh(out_v, out_f, process=False)
        trimesh.smoothing.filter_taubin(mesh, lamb=0.5, nu=0.53, iterations=4)
        return np.asarray(mesh.vertices, np.float64), out_f, lab[parent].astype(np.int32)
    # remesh: one level finer, then decimate to the target with quadrics
    import fast_simplification

    from toothseg.geometry.labels import closest_faces

    fine_v, fine_f, _ = _midpoint(v, f, levels + 1)
    reduction = float(np.clip(1.0 - target_faces / len(fine_f), 0.0, 0.99))
    out_v, out_f = fast_simplification.simplify(fine_v, fine_f.astype(np.int32), reduction)
    out_v = np.asarray(out_v, np.float64)
    out_f = np.asarray(out_f, np.int64)
    near = closest_faces(v, f, out_v[out_f].mean(axis=1))
    return out_v, out_f, lab[near].astype(np.int32)


def add_noise(vertices: np.ndarray, sigma_um: float, seed: int = 0) -> np.ndarray:
    """Isotropic Gaussian noise, ``sigma_um`` micrometres per coordinate.

    Parameters
    ----------
    vertices : (n, 3) float64
    sigma_um : float
    seed : int

    Returns
    -------
    (n, 3) float64
    """
    v = np.asarray(vertices, np.float64)
    if sigma_um <= 0:
        return v.copy()
    rng = np.random.default_rng(seed)
    return v + rng.normal(0.0, sigma_um * 1e-3, v.shape)


def make_variant(
    vertices: np.ndarray,
    faces: np.ndarray,
    face_labels: np.ndarray,
    target_faces: int,
    method: str = "loop",
    sigma_um: float = 0.0,
    seed: int = 0,
) -> Variant:
    """A finer, noisier copy of a labelled scan (subdivision, then noise).

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int
    face_labels : (m,) int
    target_faces : int
    method : {"loop", "midpoint", "remesh"}
    sigma_um : float
        Gaussian noise per coordinate in micrometres (0 = none).
    seed : int

    Returns
    -------
    Variant
    """
    v, f, lab = subdivide_labelled(vertices, faces, face_labels, target_faces, method, seed)
    return Variant(add_noise(v, sigma_um, seed), f, lab, method, float(sigma_um))
