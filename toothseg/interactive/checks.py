"""Checks on a candidate tooth of the interactive partition (issue 17).

A candidate is one snapped iso-loop of the tooth-target field.  Before one is
returned it is measured against what a tooth cut off by two clicks at its gaps
must look like, all in millimetres of the scan:

* ``extent``: its length along the click segment, over the click distance
  (the clicks sit at the two contacts, so the tooth spans about that far);
* ``rim``: how far each click lies from the candidate's boundary (a click in a
  gap lies on the tooth's rim);
* ``area``: its area over the click distance (mm): the mean height of surface per
  unit of width, which is about the same for an incisor, a premolar and a molar;
* ``depth``: how far the candidate reaches below the crown's top (a region
  that stops on the cusps misses the crown's sides);
* ``ridge``: the length-weighted mean convex curvature along the boundary (a
  boundary that climbs over a ridge instead of running in the creases);
* ``auto``: when the automatic segmentation ran, the IoU of the candidate with
  its tooth under the clicks;
* ``inside`` / ``outside``: the optional third click on the right side.

:func:`candidate_features` measures, :func:`check_candidate` judges, and
:func:`confidence_of` turns the margins into the ``confidence`` of the answer.
The limits were set on the 120 3D-IOSSeg scans by patient fold
(benchmarks/results/partition.md gives the per-fold figures).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from toothseg.geometry.topology import face_areas

__all__ = [
    "CandidateFeatures",
    "candidate_features",
    "check_candidate",
    "confidence_of",
    "rank_features",
    "predicted_iou",
    "LIMITS",
    "RANK_WEIGHTS",
]

#: (low, high) limits of each check; a candidate outside fails it
LIMITS: dict[str, tuple[float, float]] = {
    "extent": (0.75, 1.5),
    "rim": (0.0, 0.8),
    "area": (12.0, 28.0),
    "depth": (5.0, 12.0),
    "ridge": (0.0, 0.3),
    "auto": (0.6, 1.0),
}


#: weights of :func:`rank_features` for :func:`predicted_iou`: a least-squares fit of the
#: candidates' true IoU on the 120 3D-IOSSeg scans (every candidate of every tooth,
#: simulated clicks; ``benchmarks/fit_partition_checks.py rank``, which also reports
#: the same fit held out by patient fold)
RANK_WEIGHTS = np.array(
    [
        0.4015,
        0.08,
        -0.0338,
        -0.2751,
        -0.0389,
        0.4432,
        0.0766,
        -1.8503,
        -0.0007,
        -0.0028,
        0.4265,
        -0.3631,
        -0.0842,
    ]
)


def rank_features(
    vote: np.ndarray,
    level: np.ndarray,
    attempt: np.ndarray,
    extent: np.ndarray,
    rim: np.ndarray,
    area: np.ndarray,
    depth: np.ndarray,
    ridge: np.ndarray,
    span: np.ndarray,
) -> np.ndarray:
    """(c, 13) float64 the ranking features of ``c`` candidates (all arguments (c,) arrays).

    Parameters
    ----------
    vote : (c,) float64
        The concavity vote (before and after the snap).
    level : (c,) float64
        The iso-level.
    attempt : (c,) int
        1: first solve, 2: second solve, 3: the wider snap.
    extent, rim, area, depth, ridge : (c,) float64
        :class:`CandidateFeatures` (non-finite values are clipped like large ones).
    span : (c,) float64
        The click distance (mm).
    """
    a = np.minimum(np.asarray(area, np.float64), 40.0) / 20.0
    d = np.minimum(np.asarray(depth, np.float64), 15.0) / 10.0
    s = np.asarray(span, np.float64) / 10.0
    att = np.asarray(attempt)
    cols = [
        np.ones(len(att)),
        np.asarray(vote, np.float64),
        np.asarray(level, np.float64),
        np.abs(np.asarray(extent, np.float64) - 1.0),
        np.minimum(np.asarray(rim, np.float64), 5.0),
        a,
        d,
        np.minimum(np.asarray(ridge, np.float64), 1.0),
        (att == 2) * 1.0,
        (att == 3) * 1.0,
        s,
        a * s,
        d * s,
    ]
    return np.stack(cols, axis=1)


def predicted_iou(
    feat: CandidateFeatures,
    vote: float,
    level: float,
    attempt: int,
    span: float,
    weights: np.ndarray | None = None,
) -> float:
    """The IoU with the true tooth that :data:`RANK_WEIGHTS` predict for one candidate."""
    w = RANK_WEIGHTS if weights is None else np.asarray(weights, np.float64)
    x = rank_features(
        np.array([vote]),
        np.array([level]),
        np.array([attempt]),
        np.array([feat.extent]),
        np.array([feat.rim]),
        np.array([feat.area]),
        np.array([feat.depth]),
        np.array([feat.ridge]),
        np.array([span]),
    )
    return float((x @ w)[0])


@dataclass
class CandidateFeatures:
    """Measurements of one candidate (mm, mm², 1/mm).

    Attributes
    ----------
    extent : float
        Length along the click segment over the click distance.
    rim : float
        The larger of the two clicks' distances to the boundary (mm).
    area : float
        Area (mm²) over the click distance (mm).
    area_mm2 : float
    depth : float
        Top of the feature points minus the candidate's lowest point (mm).
    ridge : float
        Length-weighted mean of ``max(H, 0)`` along the boundary (1/mm).
    auto : float or None
        IoU with the automatic tooth under the clicks (None without one).
    inside_ok, outside_ok : bool or None
        The third click on the right side (None when not given).
    """

    extent: float
    rim: float
    area: float
    area_mm2: float
    depth: float
    ridge: float
    auto: float | None = None
    inside_ok: bool | None = None
    outside_ok: bool | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def candidate_features(
    vloc: np.ndarray,
    tri: np.ndarray,
    member: np.ndarray,
    faces_in: np.ndarray,
    graph: Any,
    crease: np.ndarray,
    frame: Any,
    top: float,
    auto_member: np.ndarray | None = None,
    inside_loc: int | None = None,
    outside_loc: int | None = None,
) -> CandidateFeatures:
    """Measure one candidate on the local mesh.

    Parameters
    ----------
    vloc : (r, 3) float64
        Local vertex positions (mm).
    tri : (q, 3) int64
        Local faces.
    member : (r,) bool
        The candidate's tooth vertices.
    faces_in : (q,) int or bool
        Its tooth faces.
    graph : toothseg.auto.refine.DualGraph
        Of the local mesh.
    crease : (r,) float64
        Mean curvature, negative in creases (1/mm).
    frame : toothseg.interactive.constraints.ClickFrame
    top : float
        Height (along the occlusal normal) of the highest feature point.
    auto_member : (r,) bool, optional
        The automatic segmentation's tooth under the clicks.
    inside_loc, outside_loc : int, optional
        Local vertex of the third click.
    """
    fi = np.asarray(faces_in) > 0
    span = 2.0 * frame.r
    if not member.any():
        return CandidateFeatures(0.0, np.inf, 0.0, 0.0, 0.0, np.inf)
    p = vloc[member]
    d = p - frame.mid
    xs = d @ frame.x
    extent = float(xs.max() - xs.min()) / span
    depth = float(top - (p @ frame.z).min())
    area_mm2 = float(face_areas(vloc, tri[fi]).sum())
    cut = fi[graph.fa] != fi[graph.fb]
    if cut.any():
        ea, eb = graph.ea[cut], graph.eb[cut]
        seg = np.linalg.norm(vloc[ea] - vloc[eb], axis=1)
        conv = 0.5 * (np.maximum(crease[ea], 0.0) + np.maximum(crease[eb], 0.0))
        ridge = float((seg * conv).sum() / max(seg.sum(), 1e-12))
        rim_pts = vloc[np.unique(np.concatenate([ea, eb]))]
        rim = float(max(np.linalg.norm(rim_pts - q, axis=1).min() for q in frame.points))
    else:
        ridge, rim = np.inf, np.inf
    auto = None
    if auto_member is not None and auto_member.any():
        auto = float((member & auto_member).sum() / max((member | auto_member).sum(), 1))
    return CandidateFeatures(
        extent=extent,
        rim=rim,
        area=area_mm2 / span,
        area_mm2=area_mm2,
        depth=depth,
        ridge=ridge,
        auto=auto,
        inside_ok=None if inside_loc is None else bool(member[inside_loc]),
        outside_ok=None if outside_loc is None else not bool(member[outside_loc]),
    )


def check_candidate(
    feat: CandidateFeatures, limits: dict[str, tuple[float, float]] | None = None
) -> list[str]:
    """The names of the checks a candidate fails (empty: it passes).

    Parameters
    ----------
    feat : CandidateFeatures
    limits : dict, optional
        ``{name: (low, high)}``, default :data:`LIMITS`.
    """
    lim = LIMITS if limits is None else limits
    failed = []
    for name in ("extent", "rim", "area", "depth", "ridge"):
        lo, hi = lim[name]
        val = getattr(feat, name)
        if not (lo <= val <= hi):
            failed.append(name)
    if feat.auto is not None and feat.auto < lim["auto"][0]:
        failed.append("auto")
    if feat.inside_ok is False:
        failed.append("inside")
    if feat.outside_ok is False:
        failed.append("outside")
    return failed


def _margin(val: float, lo: float, hi: float) -> float:
    """1 well inside ``[lo, hi]``, falling to 0.5 at its ends and toward 0 outside.

    A range starting at 0 (``rim``, ``ridge``) is one-sided: only its upper end counts.
    """
    if not np.isfinite(val):
        return 0.0
    width = max(hi - lo, 1e-9)
    inner = (hi - val) / width if lo <= 0.0 else min(val - lo, hi - val) / width
    return float(np.clip(0.5 + 2.0 * inner, 0.0, 1.0))


def confidence_of(
    feat: CandidateFeatures, failed: list[str], limits: dict[str, tuple[float, float]] | None = None
) -> float:
    """Confidence in [0, 1] of a candidate: the weakest check's margin.

    Above 0.5 every check passed; at or below 0.5 at least one failed (the answer
    is the best there was, flagged for the user to steer with a third click).
    """
    lim = LIMITS if limits is None else limits
    ms = [_margin(getattr(feat, k), *lim[k]) for k in ("extent", "rim", "area", "depth", "ridge")]
    if feat.auto is not None:
        ms.append(_margin(feat.auto, lim["auto"][0], 1.0 + (1.0 - lim["auto"][0])))
    c = float(min(ms))
    if failed:
        c = min(c, 0.5)
    else:
        c = max(c, 0.51)
    return round(c, 3)
