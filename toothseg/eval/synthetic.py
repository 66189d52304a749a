"""Synthetic intraoral scans of one jaw with exact FDI labels.

:func:`make_jaw` builds an open, disk-like triangle mesh (one component, one
boundary loop, genus 0) that looks like an intraoral scan: a U-shaped strip of
gum carrying a row of crowns along a dental arch, in millimetres.

Construction
------------
1. A rectangular parameter domain ``(s, w)``: ``s`` is arc length along the
   arch (``s = 0`` on the midline between the central incisors, ``s > 0`` on
   the patient's right), ``w`` is the offset across the arch (``w > 0``
   buccal, ``w < 0`` lingual).  It is triangulated as a regular grid whose
   interior vertices are jittered, so the face count is exact up to rounding.
2. A height field ``h(s, w) = gum(w) + max_k crown_k(s, w)``.  Each crown is a
   superellipse footprint with a steep ``1 - r**4`` profile plus cusp bumps
   (premolars two, molars four or five, a pointed canine, a chisel-shaped
   incisal edge).  Crowns are zero outside their footprint, so the surface
   creases *concavely* where a crown meets the gum, and neighbouring crowns
   overlap slightly so they meet in a concave V-groove above the gum.
3. The domain is bent along a dental arch ``y = D (1 - |x / A|**p)``
   (a broad U, about 50 mm wide and 40 mm deep at the tooth centres):
   ``P = C(s) + w N(s) + h e_z``.
4. An upper jaw is the mirror image ``z -> -z`` (teeth pointing down), with
   the face winding flipped so normals still point out of the tissue.
5. A rigid pose ``v -> R v + t`` is applied last.

Labels: the surface is piecewise linear, so a face belongs to a crown as soon as
one of its vertices is raised by it (the concave fold between crown and gum runs
along mesh edges, at the rim of the faces that stay flat on the gum).  The tooth
is the dominant crown at the face centroid, or that of the face's highest vertex
when the centroid falls just outside every footprint.  Vertex labels follow the
Teeth3DS convention: the majority label of the incident faces, a tooth wins a
tie.

Canonical frame (before the pose): ``+z`` superior, ``+y`` anterior, ``+x``
patient right (``right = anterior x superior``), for both jaws.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.spatial.transform import Rotation

from toothseg.errors import ToothSegError
from toothseg.types import Mesh

__all__ = [
    "SyntheticJaw",
    "TOOTH_SIZES",
    "make_jaw",
    "to_teeth3ds",
    "vertex_labels_from_faces",
]

#: Mesio-distal width, bucco-lingual width and crown height (mm) per tooth
#: position 1..8, for each jaw (textbook averages).
TOOTH_SIZES: dict[str, dict[int, tuple[float, float, float]]] = {
    "lower": {
        1: (5.4, 5.9, 8.8),
        2: (5.9, 6.3, 9.0),
        3: (6.9, 7.7, 10.0),
        4: (7.0, 7.8, 8.4),
        5: (7.1, 8.2, 7.8),
        6: (11.2, 10.5, 7.4),
        7: (10.5, 10.2, 7.0),
        8: (10.0, 9.8, 6.6),
    },
    "upper": {
        1: (8.6, 7.1, 10.2),
        2: (6.6, 6.2, 8.8),
        3: (7.6, 8.1, 10.0),
        4: (7.1, 9.2, 8.2),
        5: (6.7, 9.2, 7.6),
        6: (10.4, 11.4, 7.4),
        7: (9.8, 11.3, 7.0),
        8: (8.8, 10.6, 6.6),
    },
}

_QUADRANTS = {"upper": (1, 2), "lower": (4, 3)}  # (patient right, patient left)


@dataclass
class SyntheticJaw:
    """A synthetic scan and its exact ground truth.

    Attributes
    ----------
    mesh : Mesh
        ``vertices (n, 3) float64`` in mm, ``faces (m, 3) int64``,
        ``source_format="array"``.
    labels : (n,) int32
        FDI number per vertex, 0 for gum.
    face_labels : (m,) int32
        FDI number per face, 0 for gum.
    instances : (n,) int32
        0 for gum, 1..k for the teeth present, ordered by FDI number.
    jaw : str
        ``"upper"`` or ``"lower"``.
    pose : (4, 4) float64
        Rigid transform applied to the canonical frame
        (``v_out = pose[:3, :3] @ v + pose[:3, 3]``).
    teeth : tuple of int
        FDI numbers present, ascending.
    occlusal : (3,) float64
        Unit vector from the gum base toward the cusp tips, in the output frame.
    anterior : (3,) float64
        Unit vector toward the incisors, in the output frame.
    right : (3,) float64
        Unit vector toward the patient's right, in the output frame.
    """

    mesh: Mesh
    labels: np.ndarray
    face_labels: np.ndarray
    instances: np.ndarray
    jaw: str
    pose: np.ndarray
    teeth: tuple[int, ...] = ()
    occlusal: np.ndarray | None = None
    anterior: np.ndarray | None = None
    right: np.ndarray | None = None


# ----------------------------------------------------------------------------- helpers


def vertex_labels_from_faces(
    faces: np.ndarray, face_labels: np.ndarray, n_vertices: int
) -> np.ndarray:
    """Per-vertex labels as the majority of the incident faces' labels.

    Parameters
    ----------
    faces : (m, 3) int64
    face_labels : (m,) int
        Non-negative labels (0 = gum).
    n_vertices : int

    Returns
    -------
    (n,) int32
        Majority label per vertex; on a tie a non-zero label wins over 0 (and
        the larger label wins among non-zero labels).  Vertices in no face get 0.
    """
    faces = np.asarray(faces, dtype=np.int64)
    face_labels = np.asarray(face_labels, dtype=np.int64)
    uniq, inv = np.unique(face_labels, return_inverse=True)
    rows = faces.ravel()
    cols = np.repeat(inv, 3)
    counts = sp.coo_matrix(
        (np.ones(rows.size, dtype=np.int64), (rows, cols)), shape=(n_vertices, uniq.size)
    ).toarray()
    # tie-break: tooth beats gum, larger label beats smaller
    score = counts * (2 * uniq.size) + np.argsort(np.argsort(uniq)) + (uniq != 0) * uniq.size
    best = np.argmax(score, axis=1)
    out: np.ndarray = uniq[best].astype(np.int32)
    out[counts.sum(axis=1) == 0] = 0
    return out


def _clean_islands(faces: np.ndarray, face_labels: np.ndarray) -> np.ndarray:
    """Give every face-connected fragment of a label, except its largest patch, the label of
    its neighbours (majority over shared edges).  Removes single faces whose centroid falls
    into a sliver between two crown footprints.
    """
    import trimesh

    adj = trimesh.graph.face_adjacency(faces)
    labels = face_labels.copy()
    m = len(faces)
    for _ in range(3):
        same = labels[adj[:, 0]] == labels[adj[:, 1]]
        e = adj[same]
        g = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(m, m))
        _, comp = sp.csgraph.connected_components(g, directed=False)
        sizes = np.bincount(comp)
        # largest component per label
        order = np.lexsort((-sizes[comp], labels))
        first = np.ones(m, dtype=bool)
        first[1:] = labels[order][1:] != labels[order][:-1]
        keep_comp = np.zeros(sizes.size, dtype=bool)
        keep_comp[comp[order][first]] = True
        bad = ~keep_comp[comp]
        if not bad.any():
            break
        votes: dict[int, dict[int, int]] = {}
        for a, b in ((adj[:, 0], adj[:, 1]), (adj[:, 1], adj[:, 0])):
            sel = bad[a] & (labels[a] != labels[b])
            for ca, lb in zip(comp[a[sel]].tolist(), labels[b[sel]].tolist(), strict=True):
                d = votes.setdefault(ca, {})
                d[lb] = d.get(lb, 0) + 1
        new = {c: max(d.items(), key=lambda kv: kv[1])[0] for c, d in votes.items()}
        for c, lb in new.items():
            labels[comp == c] = lb
    return labels


def _arch_table(
    s_max: float, half_width: float, depth: float, power: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Arc-length table of the half arch ``y = D (1 - (x/A)**p)``, ``x >= 0``."""
    x = np.linspace(0.0, 3.0 * half_width, 6001)
    y = depth * (1.0 - (x / half_width) ** power)
    seg = np.hypot(np.diff(x), np.diff(y))
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] < s_max:
        raise ToothSegError("arch too short for the requested teeth")  # pragma: no cover
    return s, x, y


def _arch_points(
    s: np.ndarray, table: tuple[np.ndarray, np.ndarray, np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """Arch curve point ``C(s)`` and unit buccal normal ``N(s)`` for signed arc length."""
    st, xt, yt = table
    a = np.abs(s)
    x = np.interp(a, st, xt)
    y = np.interp(a, st, yt)
    # tangent by finite differences of the table (d/ds of (x, y))
    dx = np.gradient(xt, st)
    dy = np.gradient(yt, st)
    tx = np.interp(a, st, dx)
    ty = np.interp(a, st, dy)
    sign = np.where(s >= 0, 1.0, -1.0)
    cx = sign * x
    # dC/ds for s<0: d(-x(|s|))/ds = x'(|s|), d(y(|s|))/ds = -y'(|s|)
    tx_s = tx
    ty_s = sign * ty
    norm = np.hypot(tx_s, ty_s)
    tx_s, ty_s = tx_s / norm, ty_s / norm
    # buccal normal = tangent rotated by +90 degrees (points away from the arch centre)
    nx, ny = -ty_s, tx_s
    return np.stack([cx, y], axis=1), np.stack([nx, ny], axis=1)


def _grid(n_faces: int, length: float, width: float) -> tuple[int, int]:
    """Grid resolution (nu, nw) with 2 (nu-1)(nw-1) ~ n_faces and square-ish cells."""
    cells = n_faces / 2.0
    nw1 = max(2, int(round(np.sqrt(cells * width / length))))
    nu1 = max(2, int(round(cells / nw1)))
    return nu1 + 1, nw1 + 1


def _grid_faces(nu: int, nw: int) -> np.ndarray:
    i, j = np.meshgrid(np.arange(nu - 1), np.arange(nw - 1), indexing="ij")
    a = (i * nw + j).ravel()
    b = a + nw  # (i+1, j)
    c = b + 1  # (i+1, j+1)
    d = a + 1  # (i, j+1)
    # alternate the diagonal in a checkerboard so the mesh has no global bias
    flip = ((i + j) % 2 == 1).ravel()
    t1 = np.where(flip[:, None], np.stack([a, b, d], 1), np.stack([a, b, c], 1))
    t2 = np.where(flip[:, None], np.stack([b, c, d], 1), np.stack([a, c, d], 1))
    return np.concatenate([t1, t2]).astype(np.int64)


def _crown(kind: int, u: np.ndarray, v: np.ndarray, height: float, cusp_seed: int) -> np.ndarray:
    """Crown height over normalised footprint coordinates ``u, v`` (footprint ``r < 1``).

    ``u`` is mesio-distal (along the arch), ``v`` bucco-lingual, both scaled so
    that the footprint boundary is the superellipse ``|u|**2.5 + |v|**2.5 = 1``.
    Returns 0 outside the footprint.
    """
    r = (np.abs(u) ** 2.5 + np.abs(v) ** 2.5) ** (1.0 / 2.5)
    base = np.clip(1.0 - r**4, 0.0, None)
    if kind in (1, 2):  # chisel: incisal edge along the arch, tapering bucco-lingually
        shape = 0.78 + 0.22 * (1.0 - np.minimum(v * v, 1.0))
        h: np.ndarray = height * base * shape
    elif kind == 3:  # canine: one pointed cusp
        shape = 0.75 + 0.25 * np.exp(-(u * u + v * v) / 0.18)
        h = height * base * shape
    else:
        if kind in (4, 5):
            cusps = [(0.0, 0.42, 1.0), (0.0, -0.42, 0.75)]
        else:
            cusps = [(0.42, 0.45, 1.0), (-0.42, 0.45, 1.0), (0.42, -0.45, 0.9), (-0.42, -0.45, 0.9)]
            if kind == 6:
                cusps.append((-0.05, 0.65, 0.6))
        rng = np.random.default_rng(cusp_seed)
        bump = np.zeros_like(u)
        for cu, cv, amp in cusps:
            amp = amp * (1.0 + 0.1 * rng.standard_normal())
            bump += amp * np.exp(-((u - cu) ** 2 + (v - cv) ** 2) / (2 * 0.22**2))
        h = base * (0.82 * height + 0.22 * height * np.minimum(bump, 1.3))
    return h


def _gum(w: np.ndarray, w_lingual: float, w_buccal: float) -> np.ndarray:
    """Cross-section of the gum: a flat crest around ``w = 0`` falling steeply to the base."""
    crest = 4.0
    out = np.zeros_like(w)
    pos = w > crest
    neg = w < -crest
    out[pos] = -12.0 * ((w[pos] - crest) / (w_buccal - crest)) ** 1.6
    out[neg] = -12.0 * ((-w[neg] - crest) / (w_lingual - crest)) ** 1.6
    result: np.ndarray = out - 0.04 * w * w
    return result


def _pose_matrix(rotate: Any, rng: np.random.Generator) -> np.ndarray:
    pose = np.eye(4)
    if rotate is True:
        pose[:3, :3] = Rotation.random(random_state=rng).as_matrix()
        pose[:3, 3] = rng.uniform(-20.0, 20.0, 3)
    elif rotate is False or rotate is None:
        pass
    elif isinstance(rotate, tuple) and len(rotate) == 2:
        rot = np.asarray(rotate[0], dtype=np.float64)
        t = np.asarray(rotate[1], dtype=np.float64)
        if rot.shape != (3, 3) or t.shape != (3,):
            raise ToothSegError("rotate=(R, t) needs R (3, 3) and t (3,)")
        pose[:3, :3] = rot
        pose[:3, 3] = t
    else:
        arr = np.asarray(rotate, dtype=np.float64)
        if arr.shape == (3, 3):
            pose[:3, :3] = arr
        elif arr.shape == (4, 4):
            pose = arr.copy()
        else:
            raise ToothSegError(
                "rotate must be a bool, a (3, 3) rotation, a (4, 4) pose or (R, t); "
                f"got shape {arr.shape}"
            )
    rot = pose[:3, :3]
    if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-6) or np.linalg.det(rot) < 0:
        raise ToothSegError("rotate must be a proper rotation (orthonormal, det +1)")
    return pose


# ----------------------------------------------------------------------------- main API


def make_jaw(
    jaw: str = "lower",
    n_faces: int = 20000,
    missing: Iterable[int] = (),
    seed: int = 0,
    crowding: float = 0.0,
    rotate: Any = False,
    third_molars: bool = False,
    jitter: float = 0.3,
    arch_width: float = 50.0,
    arch_depth: float = 40.0,
) -> SyntheticJaw:
    """Generate a synthetic intraoral scan of one jaw with exact FDI labels.

    Parameters
    ----------
    jaw : {"lower", "upper"}
    n_faces : int
        Target face count, 1,000 to 2,000,000; the result is within 1 % of it.
    missing : iterable of int
        FDI numbers of teeth to leave out (the gum continues over their place).
        Codes of the other jaw, or third molars when ``third_molars`` is
        False, are rejected.
    seed : int
        Seed of every random choice (jitter, cusp sizes, crowding, pose).
    crowding : float
        0 for an ideal arch; around 1 for visibly crowded teeth (random shifts
        of about ``crowding`` mm and rotations of about ``12 * crowding`` degrees).
    rotate : bool, (3, 3) array, (4, 4) array or (R, t)
        ``True`` for a random rotation and a translation of up to 20 mm,
        ``False`` for the canonical frame, otherwise the given rigid pose.
    third_molars : bool
        Include the third molars (x8).
    jitter : float
        Random displacement of interior grid vertices, as a fraction of the
        grid spacing (0 to 0.4).
    arch_width, arch_depth : float
        Width and depth (mm) of the arch curve through the tooth centres.

    Returns
    -------
    SyntheticJaw

    Raises
    ------
    ToothSegError
        On an unknown jaw, bad face count, invalid missing codes or pose.
    """
    if jaw not in ("lower", "upper"):
        raise ToothSegError(f"jaw must be 'lower' or 'upper', got {jaw!r}")
    if not (1000 <= int(n_faces) <= 2_000_000):
        raise ToothSegError(f"n_faces must be in [1000, 2000000], got {n_faces}")
    if not (0.0 <= jitter <= 0.4):
        raise ToothSegError(f"jitter must be in [0, 0.4], got {jitter}")
    if crowding < 0:
        raise ToothSegError(f"crowding must be >= 0, got {crowding}")
    rng = np.random.default_rng(seed)
    q_right, q_left = _QUADRANTS[jaw]
    n_pos = 8 if third_molars else 7
    valid = {10 * q + p for q in (q_right, q_left) for p in range(1, n_pos + 1)}
    missing_set = {int(x) for x in missing}
    bad = sorted(missing_set - valid)
    if bad:
        raise ToothSegError(
            f"missing teeth {bad} are not teeth of this {jaw} jaw ({sorted(valid)})"
        )
    sizes = TOOTH_SIZES[jaw]

    # --- tooth layout along the arch (s > 0 = patient right)
    teeth: list[dict[str, Any]] = []
    for side, quadrant in ((1.0, q_right), (-1.0, q_left)):
        s0 = 0.0
        for pos in range(1, n_pos + 1):
            md, bl, ht = sizes[pos]
            centre = s0 + md / 2.0
            s0 += md
            fdi = 10 * quadrant + pos
            if fdi in missing_set:
                continue
            teeth.append(
                {
                    "fdi": fdi,
                    "pos": pos,
                    "s": side * centre + crowding * 0.6 * rng.standard_normal(),
                    "w": crowding * 0.8 * rng.standard_normal(),
                    "angle": np.deg2rad(12.0 * crowding * rng.standard_normal()),
                    "a": 0.5 * md * 1.12,
                    "b": 0.5 * bl,
                    "h": ht * (1.0 + 0.04 * rng.standard_normal()),
                    "cusp_seed": int(rng.integers(0, 2**31 - 1)),
                }
            )
    half_row = sum(sizes[p][0] for p in range(1, n_pos + 1))
    s_end = half_row + 4.0  # retromolar gum beyond the last tooth
    w_lingual, w_buccal = 10.0, 10.0

    # --- parameter grid
    nu, nw = _grid(int(n_faces), 2 * s_end, w_lingual + w_buccal)
    su = np.linspace(-s_end, s_end, nu)
    wv = np.linspace(-w_lingual, w_buccal, nw)
    S, W = np.meshgrid(su, wv, indexing="ij")
    if jitter > 0:
        ds = su[1] - su[0]
        dw = wv[1] - wv[0]
        jit_s = rng.uniform(-jitter, jitter, S.shape) * ds
        jit_w = rng.uniform(-jitter, jitter, S.shape) * dw
        jit_s[[0, -1], :] = 0.0
        jit_w[:, [0, -1]] = 0.0
        S = S + jit_s
        W = W + jit_w
    s = S.ravel()
    w = W.ravel()
    faces = _grid_faces(nu, nw)

    # --- height field: gum + max over crowns; labels from the dominant crown
    gum = _gum(w, w_lingual, w_buccal)

    def crowns(sq: np.ndarray, wq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        best = np.zeros(sq.shape)
        arg = np.zeros(sq.shape, dtype=np.int32)
        for t in teeth:
            ca, sa = np.cos(t["angle"]), np.sin(t["angle"])
            ls = sq - t["s"]
            lw = wq - t["w"]
            u = (ca * ls + sa * lw) / t["a"]
            v = (-sa * ls + ca * lw) / t["b"]
            inside = (np.abs(u) < 1.0) & (np.abs(v) < 1.0)
            h = np.zeros(sq.shape)
            h[inside] = _crown(t["pos"], u[inside], v[inside], t["h"], t["cusp_seed"])
            take = h > best
            best[take] = h[take]
            arg[take] = t["fdi"]
        return best, arg

    crown_h, vert_arg = crowns(s, w)
    z = gum + crown_h
    cs = s[faces].mean(axis=1)
    cw = w[faces].mean(axis=1)
    cent_h, cent_arg = crowns(cs, cw)
    # The mesh is piecewise linear: a face with any vertex raised by a crown is part of
    # that crown's wall, and the concave fold runs along the edges of the faces that
    # stay flat on the gum.  The tooth a face belongs to is the dominant crown at its
    # centroid, or (when the centroid is just outside every footprint) the crown of
    # its highest vertex.
    fv_h = crown_h[faces]
    lifted = (fv_h > 0).any(axis=1)
    top = vert_arg[faces][np.arange(len(faces)), fv_h.argmax(axis=1)]
    face_labels = np.where(lifted, np.where(cent_h > 0, cent_arg, top), 0)

    # --- bend along the arch
    table = _arch_table(s_end + 1.0, arch_width / 2.0, arch_depth, 2.6)
    c, nrm = _arch_points(s, table)
    xy = c + w[:, None] * nrm
    xy[:, 1] -= arch_depth / 2.0  # centre the arch roughly on the origin
    verts = np.column_stack([xy, z])
    if jaw == "upper":
        verts[:, 2] = -verts[:, 2]
        faces = faces[:, ::-1].copy()

    pose = _pose_matrix(rotate, rng)
    rot, trans = pose[:3, :3], pose[:3, 3]
    verts = verts @ rot.T + trans

    face_labels = _clean_islands(faces, face_labels.astype(np.int32))
    labels = vertex_labels_from_faces(faces, face_labels, verts.shape[0])
    present = tuple(sorted(int(x) for x in np.unique(face_labels) if x != 0))
    lut = np.zeros(max(present, default=0) + 1, dtype=np.int32)
    for i, f in enumerate(present, start=1):
        lut[f] = i
    instances = lut[labels].astype(np.int32)
    occl = np.array([0.0, 0.0, 1.0 if jaw == "lower" else -1.0])
    mesh = Mesh(
        vertices=np.ascontiguousarray(verts, dtype=np.float64),
        faces=np.ascontiguousarray(faces, dtype=np.int64),
        source_format="array",
        vertex_order="synthetic grid order (along the arch, then across)",
    )
    return SyntheticJaw(
        mesh=mesh,
        labels=labels,
        face_labels=face_labels,
        instances=instances,
        jaw=jaw,
        pose=pose,
        teeth=present,
        occlusal=rot @ occl,
        anterior=rot @ np.array([0.0, 1.0, 0.0]),
        right=rot @ np.array([1.0, 0.0, 0.0]),
    )


def to_teeth3ds(jaw: SyntheticJaw, id_patient: str = "synthetic") -> dict[str, Any]:
    """The Teeth3DS JSON document of a synthetic scan.

    Returns
    -------
    dict
        ``{"id_patient", "jaw", "labels", "instances", "face_labels"}`` with
        plain Python ints (JSON-serialisable).
    """
    return {
        "id_patient": id_patient,
        "jaw": jaw.jaw,
        "labels": [int(x) for x in jaw.labels],
        "instances": [int(x) for x in jaw.instances],
        "face_labels": [int(x) for x in jaw.face_labels],
    }
