"""FDI numbering of segmented teeth, and upper / lower jaw detection.

:func:`assign_fdi` maps tooth instances (``0`` = gum, ``1..k`` = teeth) of one
intraoral scan, in any pose, to FDI codes (11–18, 21–28, 31–38, 41–48).

Steps
-----
1. **Occlusal direction** (:func:`occlusal_and_anterior`).  The tooth
   centroids lie near a plane (the occlusal plane); its normal is the
   smallest-variance axis of the centroids (of the whole scan when there are
   fewer than four teeth or they are nearly collinear).  The sign is chosen so
   that the teeth stick out away from the open boundary of the scan (the gum
   base): tooth vertices are "higher" than boundary vertices.
2. **Arch.**  The centroids, projected on the occlusal plane, form a U.  For
   every in-plane angle (1 degree steps) a parabola ``y = a x^2 + b x + c`` is
   fitted in the rotated frame; the best fit with ``a < 0`` gives the arch, its
   apex (the midline, between the central incisors) and the anterior direction
   ``+y`` (from the open side of the U toward the incisors).  Each vertex of a
   tooth is projected to its nearest point on the parabola, which gives the
   tooth's signed arc-length interval along the arch (mesial / distal extent,
   centre, mesio-distal width).
3. **Numbering** per side of the midline.  The teeth of a side, ordered by arc
   length from the midline, get increasing positions ``1..8`` by dynamic
   programming against a table of average mesio-distal widths: the cost of a
   labelling adds squared errors of (a) the first tooth's centre against its
   expected distance from the midline, (b) each gap between consecutive tooth
   centres against the expected gap (a gap about one tooth wider than expected
   is a missing tooth), (c) each tooth's width against its expected width, and
   a small penalty per skipped position (a missing tooth is rarer than an
   absent third molar).  An instance may also be left unnumbered at
   ``DROP_COST`` (fragments and extra instances of a predicted segmentation,
   which would otherwise shift the numbering or leave no feasible labelling
   with nine "teeth" on a side).  A global scale of the width table and a
   shift of the midline are searched jointly.
   A second, whole-scan hypothesis numbers every side **in order** (1, 2, 3, …
   without gaps, at most ``IN_ORDER_MAX`` teeth) against a mixed-dentition
   table whose position 5 is molar-shaped (deciduous second molar), at a prior
   cost ``IN_ORDER_COST``: the 3D-IOSSeg annotators number children's teeth
   (and some missing premolars) this way, so a molar right after one premolar
   is 5, not 6 after an inserted gap.
4. **Upper or lower** (``jaw="auto"``), two cues combined in one vote:
   (a) the tables of the two jaws differ strongly in the anterior teeth
   (upper central incisor about 8.6 mm wide and wider than the lateral; lower
   central about 5.4 mm and narrower than the lateral), so step 3 is run with
   both tables and the cost difference is one term; (b) the **palate**
   (:func:`palate_coverage`): upper scans cover the inside of the arch, lower
   scans leave the tongue space open, so ``PALATE_WEIGHT * (PALATE_THRESHOLD -
   coverage)`` is added (positive = lower).  Both depend only on intrinsic
   distances and the arch frame, not on the pose.  On the 120 labelled scans
   each cue alone is 120/120 with ground-truth, oracle-mask and model instances
   (palate coverage: upper >= 0.82, lower <= 0.72).
5. **Sides.**  ``superior`` is the occlusal direction for a lower jaw and its
   opposite for an upper jaw; the patient's right is
   ``anterior x superior``.  Quadrants: upper right 1, upper left 2, lower
   left 3, lower right 4.

:func:`fdi_color` gives the fixed legend colour of each FDI code.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.optimize import minimize_scalar
from scipy.spatial import cKDTree

from toothseg.errors import InvalidMeshError

if TYPE_CHECKING:
    from toothseg.auto.fdi_model import ToothClassifier

__all__ = [
    "DENTITIONS",
    "ArchFrame",
    "FdiDetails",
    "MD_WIDTH",
    "assign_fdi",
    "assign_fdi_details",
    "fdi_color",
    "occlusal_and_anterior",
    "palate_coverage",
    "valid_fdi_codes",
    "validate_hints",
]

#: Median mesio-distal crown widths (mm) of positions 1..8 per jaw, measured as in
#: :func:`_tooth_intervals` on the 120 labelled scans of 3D-IOSSeg (close to textbook
#: averages: upper 8.6 6.6 7.6 7.1 6.7 10.4 9.8 8.8, lower 5.4 5.9 6.9 7.0 7.1 11.2 10.5 10.0).
MD_WIDTH: dict[str, np.ndarray] = {
    "upper": np.array([8.22, 6.97, 7.71, 7.26, 6.82, 10.13, 9.58, 8.52]),
    "lower": np.array([5.27, 5.94, 6.83, 7.17, 7.13, 10.79, 10.35, 9.5]),
}

#: Median arc-length distance (mm) from the arch apex to the centre of positions 1..8,
#: measured the same way (the centroid parabola runs slightly behind the incisors, so the
#: centrals sit farther from the apex than half their width).
ARCH_CENTRE: dict[str, np.ndarray] = {
    "upper": np.array([6.1, 13.8, 20.9, 28.5, 35.6, 44.4, 54.1, 61.1]),
    "lower": np.array([4.0, 9.9, 15.6, 22.8, 29.9, 39.0, 49.7, 58.5]),
}

# Cost model of the numbering (step 3); module-level so experiments can tune it.  The
# values were chosen by a small random search on the 120 labelled 3D-IOSSeg scans
# (ground-truth instances); they hold on both halves of an odd / even patient split.
TAU_FIRST = 1.5  # mm, first tooth centre vs its expected distance from the midline
TAU_GAP = 3.2  # mm, gap between consecutive centres vs the expected gap
TAU_WIDTH = 1.05  # mm, tooth width vs the expected width
WIDTH_CAP = 8.8  # cap of one tooth's width cost (robust to fragments / deciduous molars)
#: cost of leaving position p (1..8) empty before the last tooth of a side: premolars
#: (orthodontic extractions) are the most often missing interior teeth
SKIP_COST = np.array([3.6, 3.2, 3.9, 1.3, 1.3, 7.3, 4.0, 0.0])
EIGHT_COST = 1.0  # extra cost of position 8 (third molars are often absent)
SCALES = np.arange(0.88, 1.1201, 0.02)

#: Widths (mm) of positions 1..8 when a side is numbered in order with a molar-shaped
#: tooth at position 5: the mixed dentition of children (deciduous first / second
#: molars in positions 4 / 5, textbook lower 7.7 / 9.9, upper 7.3 / 9.0 mm), which the
#: 3D-IOSSeg annotators number 1..6 like permanent teeth (also used for a missing
#: premolar numbered in order).  Positions 1-3 and 6-8 are the permanent table.
IN_ORDER_WIDTH: dict[str, np.ndarray] = {
    "upper": np.array([8.22, 6.97, 7.71, 7.3, 9.6, 10.13, 9.58, 8.52]),
    "lower": np.array([5.27, 5.94, 6.83, 7.5, 10.4, 10.79, 10.35, 9.5]),
}
PALATE_MARGIN = 8.0  # mm lingual of the arch parabola where the palate cue starts
PALATE_THRESHOLD = 0.77  # palate coverage between the lower (<= 0.72) and upper (>= 0.82) scans
PALATE_WEIGHT = 40.0  # numbering-cost units per unit of palate coverage in the jaw vote
DROP_COST = 12.0  # cost of leaving an instance unnumbered (a fragment or an extra instance)
IN_ORDER_MAX = 6  # the in-order hypothesis numbers at most this many teeth per side
IN_ORDER_COST = 4.0  # prior cost of the in-order hypothesis for the whole scan

MIDLINE_RANGE = 8.0  # mm, candidate midlines around the apex
TAU_SHIFT = 4.2  # mm, prior on the midline's distance from the apex


@dataclass
class ArchFrame:
    """Pose of the dental arch of a scan.

    Attributes
    ----------
    occlusal : (3,) float64
        Unit vector from the gum base toward the cusp tips.
    anterior : (3,) float64
        Unit vector in the occlusal plane toward the incisors.
    origin : (3,) float64
        A point on the occlusal plane at the arch apex (midline).
    coeffs : (3,) float64
        Parabola ``y = a x^2 + b x + c`` in the frame (``x`` along
        ``anterior x occlusal``, ``y`` along ``anterior``) centred at the
        centroid mean, before the apex shift.
    x0 : float
        ``x`` of the apex in that frame.
    """

    occlusal: np.ndarray
    anterior: np.ndarray
    origin: np.ndarray
    coeffs: np.ndarray
    x0: float
    centre: np.ndarray
    ex: np.ndarray


@dataclass
class FdiDetails:
    """Everything :func:`assign_fdi_details` found.

    Attributes
    ----------
    jaw : str
    fdi : dict of int to int
        FDI code per numbered instance.
    frame : ArchFrame
    costs : dict of str to float
        Width-DP costs of each jaw and the palate coverage (the jaw vote).
    arc : dict of int to (float, float)
        Arc-length interval (mm) of each instance.
    method : str
        ``"learned"`` (:mod:`toothseg.auto.fdi_model`) or ``"width"`` (the width DP).
    confidence : dict of int to float
        ``fdi_confidence`` (0-1) per numbered instance: marginal probability of its
        code over all order-preserving numberings (learned method only).
    runner_up : dict of int to int
        The next most probable code per numbered instance (0 = none / unnumbered).
    numbering_confidence : float
        Probability of the whole numbering of the scan (NaN for the width method).
    warnings : list of str
        Client hints that the scan contradicts (they were honoured nevertheless).
    """

    jaw: str
    fdi: dict[int, int]
    frame: ArchFrame
    costs: dict[str, float] = field(default_factory=dict)
    arc: dict[int, tuple[float, float]] = field(default_factory=dict)
    method: str = "width"
    confidence: dict[int, float] = field(default_factory=dict)
    runner_up: dict[int, int] = field(default_factory=dict)
    numbering_confidence: float = float("nan")
    warnings: list[str] = field(default_factory=list)


# ----------------------------------------------------------------------------- validation


def _validate(
    vertices: np.ndarray, faces: np.ndarray, instances: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    inst = np.asarray(instances)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise InvalidMeshError(f"vertices must be (n, 3) with n > 0, got shape {v.shape}")
    if not np.isfinite(v).all():
        raise InvalidMeshError("vertices contain NaN or infinite values")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise InvalidMeshError(f"faces must be (m, 3) with m > 0, got shape {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        raise InvalidMeshError(f"faces must be integers, got {f.dtype}")
    if f.min() < 0 or f.max() >= len(v):
        raise InvalidMeshError(f"face indices must be in [0, {len(v) - 1}]")
    if inst.shape != (len(v),):
        raise InvalidMeshError(f"instances must be ({len(v)},), got shape {inst.shape}")
    if not np.issubdtype(inst.dtype, np.integer) or (len(inst) and inst.min() < 0):
        raise InvalidMeshError("instances must be non-negative integers (0 = gum)")
    return v, f.astype(np.int64), inst.astype(np.int64)


def valid_fdi_codes(jaw: str, third_molars: bool = True) -> set[int]:
    """FDI codes of the teeth of ``jaw`` (``"upper"`` or ``"lower"``)."""
    quads = (1, 2) if jaw == "upper" else (3, 4)
    top = 8 if third_molars else 7
    return {10 * q + p for q in quads for p in range(1, top + 1)}


# ----------------------------------------------------------------------------- step 1 + 2


def _boundary_vertices(faces: np.ndarray) -> np.ndarray:
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    key = e[:, 0] * (int(faces.max()) + 1) + e[:, 1]
    uniq, counts = np.unique(key, return_counts=True)
    b = uniq[counts == 1]
    n1 = int(faces.max()) + 1
    return np.unique(np.concatenate([b // n1, b % n1]))


def _fit_arch(p2: np.ndarray, weights: np.ndarray) -> tuple[float, np.ndarray, float]:
    """Best parabola over in-plane angles: (angle, coeffs, residual) with a < 0.

    A 1-degree grid search followed by a bounded scalar refinement, so the result does
    not depend on where the angle grid starts (i.e. on the pose of the scan).
    """
    sw = np.sqrt(weights)

    def fit(th: float) -> tuple[np.ndarray, float]:
        c, s = np.cos(th), np.sin(th)
        x = p2[:, 0] * c + p2[:, 1] * s
        y = -p2[:, 0] * s + p2[:, 1] * c
        a_mat = np.stack([x * x, x, np.ones_like(x)], axis=1) * sw[:, None]
        coef, *_ = np.linalg.lstsq(a_mat, y * sw, rcond=None)
        res = float(np.sum((a_mat @ coef - y * sw) ** 2))
        return coef, (res if coef[0] < 0 else np.inf)

    step = np.deg2rad(1.0)
    grid = np.arange(360) * step
    scores = np.array([fit(float(th))[1] for th in grid])
    k = int(np.argmin(scores))
    if not np.isfinite(scores[k]):
        return 0.0, np.array([-0.02, 0.0, 0.0]), np.inf
    opt = minimize_scalar(
        lambda th: min(fit(th)[1], 1e300),
        bounds=(grid[k] - step, grid[k] + step),
        method="bounded",
        options={"xatol": 1e-10},
    )
    th = float(opt.x) if opt.fun <= scores[k] else float(grid[k])
    coef, res = fit(th)
    return th, coef, res


def occlusal_and_anterior(
    vertices: np.ndarray, faces: np.ndarray, instances: np.ndarray
) -> ArchFrame:
    """Occlusal direction, anterior direction and arch of a segmented scan (steps 1–2).

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    instances : (n,) int
        0 = gum, 1..k = teeth.

    Returns
    -------
    ArchFrame
    """
    v, f, inst = _validate(vertices, faces, instances)
    ids = np.unique(inst[inst > 0])
    if ids.size == 0:
        cents = v.mean(axis=0, keepdims=True)
    else:
        sums = np.zeros((int(inst.max()) + 1, 3))
        np.add.at(sums, inst, v)
        cnt = np.bincount(inst, minlength=sums.shape[0])
        cents = sums[ids] / cnt[ids, None]
    centre = cents.mean(axis=0)

    # step 1: occlusal axis = normal of the plane of the centroids
    normal = None
    if len(cents) >= 4:
        _, sv, vt = np.linalg.svd(cents - centre, full_matrices=False)
        if sv[1] > 0.15 * sv[0]:
            normal = vt[2]
    if normal is None:
        vc = v - v.mean(axis=0)
        _, _, vt = np.linalg.svd(vc[:: max(1, len(vc) // 20000)], full_matrices=False)
        normal = vt[2]
    bnd = _boundary_vertices(f)
    tooth = inst > 0
    base = v[bnd] if bnd.size else v[~tooth] if (~tooth).any() else v
    top = v[tooth] if tooth.any() else v
    if np.median(top @ normal) < np.median(base @ normal):
        normal = -normal

    # step 2: the arch in the occlusal plane
    helper = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(normal, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    p2 = np.stack([(cents - centre) @ e1, (cents - centre) @ e2], axis=1)
    if len(p2) >= 3:
        th, coef, _ = _fit_arch(p2, np.ones(len(p2)))
    else:
        th, coef = 0.0, np.array([-0.02, 0.0, 0.0])
    # frame: y = anterior, x = anterior x occlusal (so x, y, occlusal is right-handed... up to sign)
    ey = -np.sin(th) * e1 + np.cos(th) * e2
    ex = np.cos(th) * e1 + np.sin(th) * e2
    x0 = float(-coef[1] / (2 * coef[0]))
    y0 = float(coef[0] * x0 * x0 + coef[1] * x0 + coef[2])
    origin = centre + x0 * ex + y0 * ey
    return ArchFrame(
        occlusal=normal, anterior=ey, origin=origin, coeffs=coef, x0=x0, centre=centre, ex=ex
    )


def _arc_coordinates(frame: ArchFrame, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed arc length (mm from the apex, positive toward ``+x``) of the nearest parabola
    point of each point, and the unit tangent (3D) of the parabola there.
    """
    a, b, c = frame.coeffs
    rel = pts - frame.centre
    x = rel @ frame.ex
    y = rel @ frame.anterior
    span = max(60.0, float(np.abs(x - frame.x0).max()) * 1.5 + 10.0)
    xs = np.linspace(frame.x0 - span, frame.x0 + span, 4001)
    ys = a * xs * xs + b * xs + c
    seg = np.hypot(np.diff(xs), np.diff(ys))
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    arc -= np.interp(frame.x0, xs, arc)
    _, idx = cKDTree(np.stack([xs, ys], axis=1)).query(np.stack([x, y], axis=1))
    slope = 2 * a * xs[idx] + b
    tan = frame.ex[None, :] + slope[:, None] * frame.anterior[None, :]
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    return np.asarray(arc[idx]), tan


def _tooth_intervals(
    frame: ArchFrame, v: np.ndarray, inst: np.ndarray, ids: np.ndarray
) -> dict[int, tuple[float, float]]:
    """Arc-length interval (centre -/+ half the mesio-distal width) of every tooth.

    The centre is the arc coordinate of the tooth centroid; the width is the
    2nd-98th percentile extent of the tooth's vertices along the arch tangent at
    that point (robust to the tight curvature of the arch at the incisors).
    """
    cents = np.array([v[inst == i].mean(axis=0) for i in ids.tolist()])
    s, tan = _arc_coordinates(frame, cents)
    out: dict[int, tuple[float, float]] = {}
    for k, i in enumerate(ids.tolist()):
        proj = (v[inst == i] - cents[k]) @ tan[k]
        lo, hi = np.percentile(proj, [2.0, 98.0])
        half = 0.5 * float(hi - lo)
        out[int(i)] = (float(s[k]) - half, float(s[k]) + half)
    return out


def palate_coverage(
    vertices: np.ndarray, faces: np.ndarray, instances: np.ndarray, frame: ArchFrame | None = None
) -> float:
    """Fraction (0..1) of the area inside the dental arch that the scan's surface covers.

    Upper scans include the palate, which spans the inside of the U between the
    molars; lower scans have an open tongue space there (at most a thin lingual gum
    rim).  The region is the part of the occlusal plane more than
    ``PALATE_MARGIN`` mm lingual of the arch parabola and anterior to the most
    posterior tooth centroid; it is sampled on a 1 mm grid, and a cell counts as
    covered when a face centroid projects into it.  Uses only the pose of the arch,
    so it does not depend on the orientation of the scan or on tooth widths.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    instances : (n,) int
    frame : ArchFrame, optional
        From :func:`occlusal_and_anterior` (computed when omitted).

    Returns
    -------
    float
        NaN when there are fewer than four teeth (no arch to look inside).
    """
    v, f, inst = _validate(vertices, faces, instances)
    ids = np.unique(inst[inst > 0])
    if ids.size < 4:
        return float("nan")
    fr = frame if frame is not None else occlusal_and_anterior(v, f, inst)
    a, b, c = fr.coeffs
    sums = np.zeros((int(inst.max()) + 1, 3))
    np.add.at(sums, inst, v)
    cents = sums[ids] / np.bincount(inst, minlength=sums.shape[0])[ids, None]
    y_back = float(((cents - fr.centre) @ fr.anterior).min())
    fc = v[f].mean(axis=1) - fr.centre
    fx, fy = fc @ fr.ex, fc @ fr.anterior
    xs = np.arange(fr.x0 - 40.0, fr.x0 + 40.0, 1.0)
    ys = np.arange(y_back, float(a * fr.x0**2 + b * fr.x0 + c), 1.0)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    inside = gy < a * gx * gx + b * gx + c - PALATE_MARGIN
    if not inside.any():
        return float("nan")
    ix = np.floor(fx - xs[0]).astype(np.int64)
    iy = np.floor(fy - ys[0]).astype(np.int64) if ys.size else ix
    ok = (ix >= 0) & (ix < xs.size) & (iy >= 0) & (iy < ys.size)
    hit = np.zeros(gx.shape, dtype=bool)
    hit[ix[ok], iy[ok]] = True
    return float((hit & inside).sum() / inside.sum())


# ----------------------------------------------------------------------------- step 3


def _in_order_centres(jaw: str) -> np.ndarray:
    """Expected centres of :data:`IN_ORDER_WIDTH`: the permanent spacing rescaled by widths."""
    wad, win, cad = MD_WIDTH[jaw], IN_ORDER_WIDTH[jaw], ARCH_CENTRE[jaw]
    steps = np.diff(cad) * (win[1:] + win[:-1]) / (wad[1:] + wad[:-1])
    return np.concatenate([[cad[0]], cad[0] + np.cumsum(steps)])


def _side_dp(
    centres: np.ndarray, widths: np.ndarray, jaw: str, scale: float, in_order: bool = False
) -> tuple[float, list[int]]:
    """Positions (1..8, increasing; 0 = dropped) of one side's teeth ordered from the midline, and
    the cost.

    Parameters
    ----------
    centres : (t,) float64
        Arc-length distance of each tooth centre from the midline, increasing.
    widths : (t,) float64
        Mesio-distal widths.
    jaw : str
    scale : float
        Scale of the expected centres and widths.
    in_order : bool
        Number the teeth 1, 2, 3, ... without gaps against :data:`IN_ORDER_WIDTH`.
    """
    n = len(centres)
    if n == 0:
        return 0.0, []
    if in_order:
        wt = IN_ORDER_WIDTH[jaw] * scale
        expect = _in_order_centres(jaw) * scale
        skip = np.full(8, 1e6)
    else:
        wt = MD_WIDTH[jaw] * scale
        expect = ARCH_CENTRE[jaw] * scale  # expected centre of position p (index p-1)
        skip = SKIP_COST
    pos = np.arange(8)
    skip_cum = np.concatenate([[0.0], np.cumsum(skip)])  # cost of skipping positions < p
    wcost = np.minimum(((widths[:, None] - wt[None, :]) / TAU_WIDTH) ** 2, WIDTH_CAP)
    unary = wcost + EIGHT_COST * (pos[None, :] == 7)
    if in_order:
        unary = unary + np.where(pos[None, :] >= IN_ORDER_MAX, 1e6, 0.0)
    # dp[i, p]: best cost with tooth i kept at position p; teeth between kept ones are
    # dropped (fragments, extra instances) at DROP_COST each
    first = ((centres[:, None] - expect[None, :]) / TAU_FIRST) ** 2
    dp = DROP_COST * np.arange(n)[:, None] + first + skip_cum[pos][None, :] + unary
    back = np.full((n, 8, 2), -1, dtype=np.int64)  # (previous kept tooth, its position)
    # cost of skipping the positions strictly between p and p'
    between = skip_cum[pos[None, :]] - skip_cum[np.minimum(pos[:, None] + 1, 8)]
    exp_gap = expect[None, :] - expect[:, None]  # [p, p']
    valid = pos[None, :] > pos[:, None]
    for i in range(1, n):
        # all previous kept teeth j < i at once: tot[j, p, p'] (earliest j, then p, wins ties)
        js = np.arange(i)
        gap = centres[i] - centres[js]
        trans = (
            ((gap[:, None, None] - exp_gap[None]) / TAU_GAP) ** 2
            + between[None]
            + DROP_COST * (i - js - 1)[:, None, None]
        )
        tot = np.where(valid[None], dp[js][:, :, None] + trans, np.inf).reshape(i * 8, 8)
        arg = np.argmin(tot, axis=0)
        cand = tot[arg, pos] + unary[i]
        better = cand < dp[i]
        dp[i] = np.where(better, cand, dp[i])
        jb, pb = np.divmod(arg, 8)
        back[i, better, 0] = jb[better]
        back[i, better, 1] = pb[better]
    final = dp + DROP_COST * (n - 1 - np.arange(n))[:, None]
    ti, tp = np.unravel_index(int(np.argmin(final)), final.shape)
    k, q = int(ti), int(tp)
    best = float(final[k, q])
    out = [0] * n
    while k >= 0:
        out[k] = q + 1
        k, q = int(back[k, q, 0]), int(back[k, q, 1])
    return best, out


def _number(
    arcs: dict[int, tuple[float, float]], jaw: str
) -> tuple[float, dict[int, tuple[int, int]]]:
    """Best (cost, {instance: (side, position)}) over scales and midlines; side +1 = +x.

    Candidate midlines are the apex of the arch and every point halfway between two
    consecutive teeth within ``MIDLINE_RANGE`` mm of it, with a Gaussian prior
    on the distance to the apex.
    """
    ids = np.array(sorted(arcs))
    lo = np.array([arcs[i][0] for i in ids])
    hi = np.array([arcs[i][1] for i in ids])
    mid = (lo + hi) / 2.0
    width = hi - lo
    srt = np.sort(mid)
    contacts = (srt[1:] + srt[:-1]) / 2.0
    shifts = np.concatenate([[0.0], contacts[np.abs(contacts) < MIDLINE_RANGE]])
    best_cost = np.inf
    best: dict[int, tuple[int, int]] = {}
    for shift in shifts:
        c = mid - shift
        prior = (shift / TAU_SHIFT) ** 2
        sides = []
        for sgn in (1.0, -1.0):
            sel = np.where(sgn * c > 0)[0]
            order = sel[np.argsort(sgn * c[sel])]
            sides.append((sgn, order))
        for scale, in_order in itertools.product(SCALES, (False, True)):
            total = prior + (IN_ORDER_COST if in_order else 0.0)
            assign: dict[int, tuple[int, int]] = {}
            for sgn, order in sides:
                cost, posn = _side_dp(sgn * c[order], width[order], jaw, float(scale), in_order)
                total += cost
                for k, p in zip(order.tolist(), posn, strict=True):
                    if p > 0:
                        assign[int(ids[k])] = (int(sgn), p)
            if total < best_cost:
                best_cost = total
                best = assign
    return float(best_cost), best


# ----------------------------------------------------------------------------- public API


#: the values of the ``dentition`` hint
DENTITIONS = ("permanent", "mixed")
#: the ``missing_teeth`` hint as callers give it: FDI numbers, a comma-separated string, or None
MissingTeeth = Iterable[int | str] | str | None

#: a hint is "contradicted" when the unhinted numbering disagrees at this confidence
HINT_WARN_CONFIDENCE = 0.9


def validate_hints(
    missing_teeth: MissingTeeth = None, dentition: str | None = None
) -> tuple[frozenset[int], str | None]:
    """Check the client's numbering hints.

    Parameters
    ----------
    missing_teeth : iterable of int, or a comma-separated str, optional
        Permanent FDI codes (11-18, 21-28, 31-38, 41-48) the client knows to be absent.
    dentition : {"permanent", "mixed"}, optional

    Returns
    -------
    (frozenset of int, str or None)

    Raises
    ------
    toothseg.errors.HintError
        A code that is not a permanent FDI tooth, or an unknown dentition.
    """
    from toothseg.errors import HintError

    if missing_teeth is None:
        codes: list[int | str] = []
    elif isinstance(missing_teeth, str):
        codes = [c.strip() for c in missing_teeth.replace(";", ",").split(",") if c.strip()]
    else:
        codes = list(missing_teeth)
    valid = valid_fdi_codes("upper") | valid_fdi_codes("lower")
    out = set()
    for c in codes:
        try:
            k = int(str(c).strip())
        except ValueError:
            raise HintError(
                f"missing_teeth: {c!r} is not an FDI number (11-18, 21-28, 31-38, 41-48)"
            ) from None
        if k not in valid:
            raise HintError(
                f"missing_teeth: {k} is not a permanent FDI tooth (11-18, 21-28, 31-38, 41-48)"
            )
        out.add(k)
    if dentition is not None:
        dentition = str(dentition).strip().lower() or None
        if dentition is not None and dentition not in DENTITIONS:
            raise HintError(f"dentition must be 'permanent' or 'mixed', got {dentition!r}")
    return frozenset(out), dentition


def assign_fdi_details(
    vertices: np.ndarray,
    faces: np.ndarray,
    instances: np.ndarray,
    jaw: str = "auto",
    *,
    missing_teeth: MissingTeeth = None,
    dentition: str | None = None,
    method: str = "auto",
    classifier: ToothClassifier | None = None,
) -> FdiDetails:
    """Like :func:`assign_fdi`, returning the frame, costs and confidences as well.

    Parameters
    ----------
    vertices, faces, instances, jaw
        As :func:`assign_fdi`.
    missing_teeth, dentition
        Client hints (:func:`validate_hints`), learned method only.
    method : {"auto", "learned", "width"}
        ``"auto"`` uses the learned classifier (:mod:`toothseg.auto.fdi_model`) when it is
        installed, else the width DP.
    classifier : toothseg.auto.fdi_model.ToothClassifier, optional
        Instead of the shipped one (cross-validation).
    """
    from toothseg.auto import fdi_model as fm

    if jaw not in ("auto", "upper", "lower"):
        raise InvalidMeshError(f"jaw must be 'auto', 'upper' or 'lower', got {jaw!r}")
    if method not in ("auto", "learned", "width"):
        raise InvalidMeshError(f"method must be 'auto', 'learned' or 'width', got {method!r}")
    missing, dentition = validate_hints(missing_teeth, dentition)
    v, f, inst = _validate(vertices, faces, instances)
    frame = occlusal_and_anterior(v, f, inst)
    ids = np.unique(inst[inst > 0])
    if ids.size == 0:
        return FdiDetails(
            jaw="lower" if jaw == "auto" else jaw, fdi={}, frame=frame, numbering_confidence=1.0
        )
    arcs = _tooth_intervals(frame, v, inst, ids)
    jaws = ("upper", "lower") if jaw == "auto" else (jaw,)
    results = {j: _number(arcs, j) for j in jaws}
    palate = palate_coverage(v, f, inst, frame) if jaw == "auto" else float("nan")
    if jaw == "auto":
        # width / gap fit margin (positive favours lower) plus the palate cue
        vote = results["upper"][0] - results["lower"][0]
        if np.isfinite(palate):
            vote += PALATE_WEIGHT * (PALATE_THRESHOLD - palate)
        chosen = "lower" if vote > 0 else "upper"
    else:
        chosen = jaw
    # step 5: which side of +x is the patient's right
    superior = frame.occlusal if chosen == "lower" else -frame.occlusal
    right = np.cross(frame.anterior, superior)
    plus_x_is_right = float(right @ frame.ex) > 0
    q_right, q_left = (1, 2) if chosen == "upper" else (4, 3)
    costs = {**{j: r[0] for j, r in results.items()}, "palate": palate}
    clf = None
    if method != "width":
        clf = classifier if classifier is not None else fm.default_classifier()
        if clf is None and method == "learned":
            from toothseg.errors import ModelError

            raise ModelError("the learned FDI model (models/toothseg_fdi.npz) is not installed")
    if clf is None:
        _, assign = results[chosen]
        fdi: dict[int, int] = {}
        for i, (side, p) in assign.items():
            on_right = (side > 0) == plus_x_is_right
            fdi[i] = 10 * (q_right if on_right else q_left) + p
        warn = (
            ["missing_teeth / dentition hints need the learned FDI model; ignored"]
            if (missing or dentition)
            else []
        )
        return FdiDetails(jaw=chosen, fdi=fdi, frame=frame, costs=costs, arc=arcs, warnings=warn)

    sigma_right = 1 if plus_x_is_right else -1

    def code(label: int) -> int:
        if label < 0:
            return 0
        sg, p = fm.label_side_pos(int(label))
        return 10 * (q_right if sg == sigma_right else q_left) + p

    desc = fm.tooth_descriptors(v, f, inst, frame, ids)
    order = np.argsort(desc[:, 0], kind="stable")
    if clf.chain is not None:  # structured model: learned transitions (fdi_model.chain_assignment)
        unary, pair, start, end = fm.chain_potentials(desc[order], chosen == "upper", clf)
        logp = np.empty_like(unary)
        logp[order] = unary
    else:
        logp = fm.label_log_probs(desc, chosen == "upper", clf)
    if clf.dp_bonus:
        row_of = {int(i): k for k, i in enumerate(ids.tolist())}
        for i, (side, p) in results[chosen][1].items():  # the width DP's vote (product of experts)
            logp[row_of[i], fm.side_pos_label(side, p)] += clf.dp_bonus
    quads = {q_right, q_left}
    other_jaw = sorted(c for c in missing if c // 10 not in quads)
    mine = {c for c in missing if c // 10 in quads}
    miss_pos = {(sigma_right if c // 10 == q_right else -sigma_right, c % 10) for c in mine}
    drop = (fm.chain_drop_probs(desc, clf) if clf.chain is not None else fm.drop_probs(desc))[order]

    def solve(prior: np.ndarray | None) -> fm.Assignment:
        if clf.chain is not None:
            return fm.chain_assignment(logp[order], pair, start, end, prior, drop)
        return fm.ordered_assignment(logp[order], prior, drop)

    base = solve(None)
    hinted = bool(mine) or dentition == "mixed"
    res = solve(fm.hint_prior(miss_pos, dentition)) if hinted else base
    warnings: list[str] = []
    if other_jaw:
        warnings.append(
            f"missing_teeth lists {', '.join(map(str, other_jaw))}, not teeth of this "
            f"{chosen} jaw; those codes were ignored"
        )
    base_codes = {
        code(int(lb)): float(c)
        for lb, c in zip(base.labels, base.confidence, strict=True)
        if lb >= 0
    }
    for c in sorted(mine):
        if base_codes.get(c, 0.0) >= HINT_WARN_CONFIDENCE:
            warnings.append(
                f"missing_teeth says {c} is absent, but a tooth looks like {c} "
                f"(confidence {base_codes[c]:.2f} without the hint); numbered without {c}"
            )
    final_codes = [code(int(lb)) for lb in res.labels]
    used_missing = sorted(set(final_codes) & mine)
    if used_missing:
        warnings.append(
            f"more teeth than missing_teeth leaves room for: {', '.join(map(str, used_missing))} "
            "numbered although listed as missing"
        )
    if dentition == "mixed":
        strong = sorted(
            c for c, p in base_codes.items() if c % 10 >= 7 and p >= HINT_WARN_CONFIDENCE
        )
        kept = sorted(c for c in final_codes if c % 10 >= 7)
        if kept:
            warnings.append(
                f"dentition=mixed, but there are more teeth on a side than a mixed dentition has: "
                f"{', '.join(map(str, kept))} numbered as permanent second / third molars"
            )
        elif strong:
            warnings.append(
                f"dentition=mixed, but {', '.join(map(str, strong))} look like permanent "
                "second/third molars (confidence >= 0.9 without the hint); numbered as a mixed "
                "dentition"
            )
    fdi = {}
    confidence: dict[int, float] = {}
    runner: dict[int, int] = {}
    for k, lb, c, ru in zip(order.tolist(), res.labels, res.confidence, res.runner_up, strict=True):
        if lb < 0:
            continue
        i = int(ids[k])
        fdi[i] = code(int(lb))
        confidence[i] = round(float(c), 4)
        runner[i] = code(int(ru))
    return FdiDetails(
        jaw=chosen,
        fdi=fdi,
        frame=frame,
        costs=costs,
        arc=arcs,
        method="learned",
        confidence=confidence,
        runner_up=runner,
        numbering_confidence=round(float(res.joint), 4),
        warnings=warnings,
    )


def assign_fdi(
    vertices: np.ndarray, faces: np.ndarray, instances: np.ndarray, jaw: str = "auto", **kwargs: Any
) -> tuple[str, dict[int, int]]:
    """FDI code of every tooth instance of one scan (see the module docstring for the method).

    Parameters
    ----------
    vertices : (n, 3) float64
        In millimetres, any pose.
    faces : (m, 3) int64
    instances : (n,) int
        0 = gum, 1..k = teeth (ids need not be contiguous).
    jaw : {"auto", "upper", "lower"}
        ``"auto"`` detects the jaw from the tooth widths and the palate.
    **kwargs
        ``missing_teeth``, ``dentition``, ``method``, ``classifier`` of
        :func:`assign_fdi_details`.

    Returns
    -------
    jaw : str
        ``"upper"`` or ``"lower"`` (``"lower"`` for ``"auto"`` when there are no teeth).
    fdi : dict of int to int
        FDI code per instance id (each code used at most once); instances judged to be
        fragments / extras are left out (callers treat them as gum).

    Raises
    ------
    InvalidMeshError
        On malformed arrays or an unknown ``jaw``.
    """
    d = assign_fdi_details(vertices, faces, instances, jaw, **kwargs)
    return d.jaw, d.fdi


def fdi_color(fdi: int) -> tuple[int, int, int]:
    """Fixed legend colour (8-bit RGB) of an FDI code; gum (0) is pink.

    Position 1..8 sets the hue (incisors blue … molars red-orange), the
    quadrant sets lightness and saturation, so all 32 codes differ.
    Unknown codes are grey.

    Parameters
    ----------
    fdi : int

    Returns
    -------
    (r, g, b) : tuple of int in 0..255
    """
    fdi = int(fdi)
    if fdi == 0:
        return (236, 160, 170)
    quad, pos = divmod(fdi, 10)
    if quad not in (1, 2, 3, 4) or not 1 <= pos <= 8:
        return (128, 128, 128)
    import colorsys

    hue = [0.60, 0.52, 0.42, 0.30, 0.20, 0.10, 0.02, 0.85][pos - 1]
    light = {1: 0.40, 2: 0.60, 3: 0.48, 4: 0.68}[quad]
    sat = {1: 0.80, 2: 0.65, 3: 0.70, 4: 0.60}[quad]
    r, g, b = colorsys.hls_to_rgb(hue, light, sat)
    return (int(round(r * 255)), int(round(g * 255)), int(round(b * 255)))
