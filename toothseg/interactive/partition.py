"""Interactive two-click tooth partition by a tooth-target harmonic field (paper 001).

>>> ctx = prepare_partition("scan.ply")                          # once per mesh
>>> part = partition_tooth(ctx, [[x0, y0, z0], [x1, y1, z1]])    # per click pair
>>> part.to_dict()   # {"boundary": [[x, y, z], ...], "vertices": [...], "fdi": 36, "elapsed_ms":
41.2,
...                  #  "confidence": 0.8, "checks_failed": [], ...}
>>> partition_tooth(ctx, clicks, inside=[x2, y2, z2])           # a third click steers it

Per click pair: snap and check the clicks; find the feature (FS) points on the
tooth and the background points around it (paper 001's BS lines, the crowns of the
two neighbours, the scan border and the rim of the local region); solve the
damped harmonic field on that region (on ~0.8 mm voxel clusters for finer scans);
extract the closed iso-loops of nine levels; snap each distinct candidate onto the
curvature crease with the automatic pipeline's dual-graph min-cut; vote by the
concavity along the loop before and after the snap; measure every candidate
(:mod:`toothseg.interactive.checks`) and return the one of highest predicted IoU,
after a wider snap and a second solve with more constraints when the first solve's
best predicts under 0.9, flagging the answer's ``confidence`` by the checks' limits.  An optional
third click (``inside`` / ``outside``) adds a constraint
and must end up on its side.  Optionally the lingual part
is replaced by a planar NURBS and the tooth is cut off with the implicit
signed-distance field (that boundary need not run along mesh edges).  Where this
departs from the paper, and why, is measured in benchmarks/results/partition.md.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from toothseg.errors import PartitionError, ToothSegError
from toothseg.interactive.constraints import (
    background_points,
    click_frame,
    feature_points,
    neighbour_points,
)
from toothseg.interactive.context import PartitionContext, prepare_partition
from toothseg.interactive.field import (
    DEFAULT_F_L,
    DEFAULT_F_S,
    DEFAULT_LAMBDA,
    DEFAULT_WEIGHT,
    cluster_mesh,
    damped_laplacian,
    solve_local_field,
)
from toothseg.interactive.isoloops import candidate_loops, local_mesh, order_loop

__all__ = [
    "Partition",
    "PartitionParams",
    "partition_tooth",
    "prepare_partition",
    "PartitionContext",
    "merge_labels",
]


@dataclass(frozen=True)
class PartitionParams:
    """Parameters of paper 001 (§4.2) and of the local solve.

    Attributes
    ----------
    f_s, f_l, lam : float
        Eq. 5–6: weight factor of edges with a concave end, of the others, and the
        concavity threshold.
    weight : float
        Soft-constraint weight ``w`` (Eq. 8–9).
    snap : bool
        Move the chosen loop onto the nearby curvature crease with the automatic
        pipeline's max-flow min-cut (paper 000, Eq. 12–13) before the cut.
    snap_band_mm : float
        How far (mm) that cut may move the loop outward (onto the gum).
    snap_inward_mm : float, optional
        How far (mm) it may move the loop inward, into the candidate (``snap_band_mm``
        when None).  1 mm: with 3 mm the cut found the crease of a lower incisor's
        lingual fossa and cut that face off (benchmarks/results/partition.md, "Why the misses").
        Where the field runs on voxel clusters (finer scans) the full band is used.
    checks : bool
        Check the candidates (:mod:`toothseg.interactive.checks`) and fall back to the
        next ones, or to a second solve with more background, when the best fails;
        off, the best voted candidate is returned as is.
    limits : dict, optional
        ``{check: (low, high)}`` overriding :data:`toothseg.interactive.checks.LIMITS`.
    rank, rank_second : bool, float
        Return the candidate of highest :func:`~toothseg.interactive.checks.predicted_iou`
        (a linear fit of the true IoU on the candidates' measurements, held out by patient
        fold in benchmarks/results/partition.md) among those that keep the third
        click on its side and agree with the automatic tooth; solve again with more
        constraints when the first solve's best predicts under ``rank_second``.  Off, the
        limits decide (the best voted candidate that passes them), as they do on scans
        fine enough for the field to be solved on voxel clusters (``coarse_mm``): the
        weights were fitted on 0.8 mm edges.
    vote_slack : float
        Of the candidates that pass the checks, the largest (area) whose vote is within
        this of the best vote is returned (0: the best voted one).  Fitted by patient
        fold with ``benchmarks/fit_partition_checks.py --slack``.
    more_features : bool
        The second solve also holds the crown's sides between the clicks at 1.
    max_grow, grow_band_mm : int, float
        When no candidate passes, the ``max_grow`` best voted ones are also snapped with
        a band of ``grow_band_mm`` (mm) and the neighbours held off, as more candidates.
    region_scale, region_pad_mm : float
        The solve region is at most ``region_scale * r + region_pad_mm`` around the
        solve centre (``r``: half the click distance); the extraction sphere is
        that ball less two edge lengths.
    region_drop_mm : float
        The solve centre lies this far below the mean of the feature points.
    region_min_mm : float
        ... and the region's radius is at least this (incisors are narrow but tall).
    snap_skip : float
        A candidate loop whose tooth differs from the last snapped one by less than
        this fraction of its vertices is not snapped again.
    max_snaps, max_snaps_large, large_region : int
        Snap at most ``max_snaps`` distinct candidates (the most concave ones), and
        ``max_snaps_large`` when the solve region has more than ``large_region``
        vertices (fine scans: each snap costs ~20 ms there).
    coarse_mm : float
        On meshes with a median edge under ``0.6 * coarse_mm`` the field and its
        iso-loops are computed on voxel clusters of this size
        (:func:`~toothseg.interactive.field.cluster_mesh`); the candidates are then
        snapped and voted on at full resolution.  0 turns it off.
    """

    f_s: float = DEFAULT_F_S
    f_l: float = DEFAULT_F_L
    lam: float = DEFAULT_LAMBDA
    weight: float = DEFAULT_WEIGHT
    region_scale: float = 2.0
    region_pad_mm: float = 6.0
    region_drop_mm: float = 3.0
    region_min_mm: float = 12.0
    coarse_mm: float = 0.8
    snap_skip: float = 0.1
    max_snaps: int = 9
    max_snaps_large: int = 4
    large_region: int = 8000
    fs_depth: float = 0.5
    snap: bool = True
    snap_band_mm: float = 3.0
    snap_inward_mm: float | None = 1.0
    checks: bool = True
    limits: dict[str, tuple[float, float]] | None = None
    vote_slack: float = 0.0
    rank: bool = True
    rank_second: float = 0.9
    max_grow: int = 2
    more_features: bool = True
    grow_band_mm: float = 6.0


@dataclass
class Partition:
    """One tooth cut off by two clicks.

    Attributes
    ----------
    boundary : (k, 3) float64
        Closed boundary polyline (first point not repeated).
    vertices : (t,) int64
        Input vertex ids of the tooth.
    fdi : int
        Suggested FDI number (0 when unknown).
    elapsed_ms : float
    level : float
        Iso-level of the chosen loop.
    refined_lingual : bool
        Whether the lingual part was replaced by the planar spline.
    confidence : float
        In [0, 1]: above 0.5 the tooth passed every check
        (:func:`toothseg.interactive.checks.confidence_of`); at or below 0.5 it is the
        best candidate there was and failed ``checks_failed`` (a third click,
        ``inside`` or ``outside``, steers it).
    checks_failed : list of str
        Names of the checks it failed (``extent``, ``rim``, ``area``, ``depth``,
        ``ridge``, ``auto``, ``inside``, ``outside``).
    work_member : (k_work,) bool
        The tooth on the working mesh (for evaluation).
    work_field : dict
        ``{"ids", "phi"}``: the local field, for evaluation and debugging.
    timings_ms : dict
    """

    boundary: np.ndarray
    vertices: np.ndarray
    fdi: int
    elapsed_ms: float
    level: float
    refined_lingual: bool = False
    confidence: float = 1.0
    checks_failed: list[str] = field(default_factory=list)
    work_member: np.ndarray | None = field(default=None, repr=False)
    work_field: dict[str, Any] = field(default_factory=dict, repr=False)
    timings_ms: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """The document the CLI writes and the API returns."""
        return {
            "boundary": np.round(self.boundary, 4).tolist(),
            "vertices": [int(i) for i in self.vertices],
            "fdi": int(self.fdi),
            "elapsed_ms": round(float(self.elapsed_ms), 3),
            "level": round(float(self.level), 3),
            "refined_lingual": bool(self.refined_lingual),
            "confidence": round(float(self.confidence), 3),
            "checks_failed": list(self.checks_failed),
        }


#: checks a returned candidate must pass when any candidate does (the ranking decides the rest)
_HARD_CHECKS = {"inside", "outside", "auto"}


def _suggest_fdi(ctx: PartitionContext, member: np.ndarray) -> int:
    if ctx.auto_labels is None:
        return 0
    lab = ctx.auto_labels[member]
    lab = lab[lab > 0]
    if lab.size == 0:
        return 0
    vals, cnt = np.unique(lab, return_counts=True)
    return int(vals[np.argmax(cnt)])


def _snap_faces(
    crease: np.ndarray,
    lm: Any,
    vloc: np.ndarray,
    member: np.ndarray,
    band_mm: float,
    graph: Any,
    inward_mm: float | None = None,
) -> np.ndarray:
    """(q,) int32 face labels (1 = tooth) after the automatic pipeline's dual-graph min-cut.

    ``crease`` : (r,) float64 — mean curvature of the local vertices.
    """
    from toothseg.auto.refine import refine_faces

    flab: np.ndarray = (member[lm.tri].sum(axis=1) >= 2).astype(np.int32)
    if flab.sum() == 0:
        return flab
    return np.asarray(
        refine_faces(
            vloc,
            lm.tri,
            flab,
            crease,
            band_mm=band_mm,
            inward_mm=band_mm if inward_mm is None else inward_mm,
            on="faces",
            graph=graph,
        )
    )


def _grown_faces(
    crease: np.ndarray,
    lm: Any,
    vloc: np.ndarray,
    member: np.ndarray,
    stop: np.ndarray,
    band_mm: float,
    graph: Any,
) -> np.ndarray:
    """(q,) int32 tooth faces (1) of a wider snap from ``member``, the neighbours held off.

    The candidate and the faces around the ``stop`` vertices (the neighbours' crowns and
    the background points, as other instances) go into the dual-graph min-cut together,
    so the tooth may grow by up to ``band_mm`` onto the gum but not into a neighbour.
    """
    from toothseg.auto.refine import refine_faces

    flab: np.ndarray = (member[lm.tri].sum(axis=1) >= 2).astype(np.int32)
    if flab.sum() == 0 or stop.size == 0:
        return flab
    near = np.zeros(len(vloc), bool)
    near[stop] = True
    other = near[lm.tri].any(axis=1) & (flab == 0)
    lab = np.where(other, 2, flab).astype(np.int32)
    out = np.asarray(
        refine_faces(
            vloc,
            lm.tri,
            lab,
            crease,
            band_mm=band_mm,
            inward_mm=0.5 * band_mm,
            on="faces",
            graph=graph,
        )
    )
    result: np.ndarray = (out == 1).astype(np.int32)
    return result


def _vote(
    lm: Any,
    vloc: np.ndarray,
    crease: np.ndarray,
    loops: list[Any],
    prm: PartitionParams,
    cap: int,
    graph: Any = None,
) -> tuple[list[tuple[Any, np.ndarray, float]], Any]:
    """Every distinct candidate loop, snapped, with its vote:
    ``([(loop, tooth faces, vote)], dual graph)``.

    Every segment of a loop votes with its length times the crease's concavity there.
    Each distinct candidate (at most ``cap``, the most concave) is also moved onto the
    crease by the snap, and the concavity along the snapped boundary is added: the
    loop whose snapped version runs in creases all the way round collects the most
    (benchmarks/results/partition.md compares the votes).  The list is in level order.
    """
    from toothseg.geometry.topology import dual_graph

    if graph is None:
        graph = dual_graph(vloc, lm.tri)
    conc = np.maximum(-crease, 0.0)
    arc_len = np.linalg.norm(vloc[graph.ea] - vloc[graph.eb], axis=1)
    arc_conc = 0.5 * (conc[graph.ea] + conc[graph.eb])
    distinct: list[Any] = []
    last = None
    for lp in loops:
        # a candidate within a few per cent of the last one snaps to the same crease
        if last is not None and (lp.member != last).sum() < prm.snap_skip * last.sum():
            continue
        last = lp.member
        distinct.append(lp)
    if len(distinct) > cap:  # the most concave ones, in level order
        distinct = sorted(
            sorted(distinct, key=lambda lp: -lp.concavity)[:cap], key=lambda lp: lp.level
        )
    out = []
    for lp in distinct:
        if prm.snap:
            snapped = _snap_faces(
                crease, lm, vloc, lp.member, prm.snap_band_mm, graph, prm.snap_inward_mm
            )
            cut = snapped[graph.fa] != snapped[graph.fb]
            post = float((arc_len[cut] * arc_conc[cut]).sum() / max(arc_len[cut].sum(), 1e-12))
        else:
            snapped = (lp.member[lm.tri].sum(axis=1) >= 2).astype(np.int32)
            post = 0.0
        out.append((lp, snapped, lp.concavity + post))
    return out, graph


def _coarse_local_mesh(
    lm: Any, cluster: np.ndarray, vc: np.ndarray, fc: np.ndarray, centre: np.ndarray, radius: float
) -> Any:
    """The :class:`~toothseg.interactive.isoloops.LocalMesh` of the voxel-clustered region."""
    from toothseg.interactive.isoloops import LocalMesh

    nc = len(vc)
    e = np.sort(np.concatenate([fc[:, [0, 1]], fc[:, [1, 2]], fc[:, [2, 0]]]), axis=1)
    key = np.unique(e[:, 0] * nc + e[:, 1])  # the rows of np.unique(e, axis=0), faster
    e = np.stack([key // nc, key % nc], axis=1)
    rim = np.zeros(nc, bool)
    rim[cluster[lm.rim]] = True
    inside = np.linalg.norm(vc - centre, axis=1) <= radius
    return LocalMesh(
        ids=np.arange(nc), faces=np.arange(len(fc)), tri=fc, edges=e, rim=rim, inside=inside
    )


def _members_of(
    lm: Any, vloc: np.ndarray, faces_in: np.ndarray, fallback: np.ndarray
) -> np.ndarray:
    """(r,) bool tooth vertices from tooth faces (Teeth3DS majority rule)."""
    from toothseg.geometry.labels import vertex_labels_from_face_labels

    vl = vertex_labels_from_face_labels(lm.tri, faces_in, len(vloc)) > 0
    return np.asarray(vl) if vl.any() else fallback


def _edge_boundary(graph: Any, faces_in: np.ndarray, vloc: np.ndarray) -> np.ndarray:
    """(k, 3) the longest closed cycle of mesh edges between tooth and non-tooth faces.

    Parameters
    ----------
    graph : toothseg.auto.refine.DualGraph
        Of the local mesh.
    faces_in : (q,) int or bool
        Tooth faces.
    vloc : (r, 3) float64
    """
    fi = np.asarray(faces_in) > 0
    cut = fi[graph.fa] != fi[graph.fb]
    a, b = graph.ea[cut], graph.eb[cut]
    if a.size == 0:
        return np.zeros((0, 3))
    nbr: dict[int, list[int]] = {}
    for x, y in zip(
        a.tolist(), b.tolist(), strict=True
    ):  # the loop's edges (hundreds), not the mesh
        nbr.setdefault(x, []).append(y)
        nbr.setdefault(y, []).append(x)
    seen: set[int] = set()
    best: list[int] = []
    for start in nbr:
        if start in seen:
            continue
        path, prev, cur = [start], -1, start
        seen.add(start)
        while True:
            nxt = [w for w in nbr[cur] if w != prev and (w not in seen or w == start)]
            if not nxt or nxt[0] == start:
                break
            prev, cur = cur, nxt[0]
            seen.add(cur)
            path.append(cur)
        if len(path) > len(best):
            best = path
    return np.asarray(vloc[np.asarray(best, dtype=np.int64)])


def _extra_click(ctx: PartitionContext, point: Any, name: str) -> int:
    """Working vertex of the optional third click (``inside`` or ``outside``)."""
    from toothseg.errors import ClickError

    try:
        p = np.asarray(point, dtype=np.float64)
    except (TypeError, ValueError):
        raise ClickError(f"{name} must be one [x, y, z] triple") from None
    if p.shape != (3,) or not np.isfinite(p).all():
        raise ClickError(f"{name} must be one finite [x, y, z] triple, got shape {p.shape}")
    dist, idx = ctx.kdtree().query(p)
    tol = max(0.5, 1.5 * ctx.median_edge)
    if dist > tol:
        raise ClickError(
            f"the {name} click at {p.round(3).tolist()} is off the mesh: {dist:.2f} mm "
            f"from the nearest vertex (tolerance {tol:.2f} mm)"
        )
    return int(idx)


def partition_tooth(
    ctx: PartitionContext,
    points: Any,
    refine_lingual: bool = False,
    params: PartitionParams | None = None,
    inside: Any = None,
    outside: Any = None,
) -> Partition:
    """Cut one tooth off with two clicks at its interproximal gaps.

    Every candidate loop is checked (:mod:`toothseg.interactive.checks`: extent along
    the clicks, the clicks on its rim, area and depth for the click distance, convex
    ridges crossed, agreement with the automatic tooth when there is one) and the one
    of highest :func:`~toothseg.interactive.checks.predicted_iou` that keeps a third
    click on its side (and agrees with the automatic tooth) is returned.  When the first
    solve's best predicts under ``params.rank_second``, the best candidates are also
    snapped wider and the field is solved again with more background points (the
    neighbours' crowns down to the gum and the gum below the clicks), and all are
    ranked together.  A tooth that fails the checks' limits is returned with a
    :attr:`Partition.confidence` of at most 0.5 (``params.rank = False``: the best
    voted candidate that passes the limits, as before).

    Parameters
    ----------
    ctx : PartitionContext
        From :func:`prepare_partition`.
    points : (2, 3) float
        The clicks, on the mesh, at the two gaps either side of the tooth.
    refine_lingual : bool
        Replace a flat, indistinct lingual part of the loop by a spline in the plane
        through its ends and a lingual background point (paper 001 §3.3).
    params : PartitionParams, optional
    inside, outside : (3,) float, optional
        A third click on the tooth (held at 1) or off it (held at 0); the answer
        then also has to have it on that side.

    Returns
    -------
    Partition

    Raises
    ------
    ClickError
        Clicks off the mesh, too far apart or too close, or on the same side; a
        third click off the mesh or out of reach of the tooth.
    PartitionError
        The field has no iso-loop that closes around the tooth.
    """
    from toothseg.errors import ClickError
    from toothseg.interactive.checks import (
        candidate_features,
        check_candidate,
        confidence_of,
        predicted_iou,
    )

    prm = params or PartitionParams()
    t0 = time.perf_counter()
    tm: dict[str, float] = {}

    def lap(name: str, since: float) -> float:
        now = time.perf_counter()
        tm[name] = round((now - since) * 1e3, 3)
        return now

    L = ctx.laplacian(prm.f_s, prm.f_l, prm.lam)
    t = lap("setup", t0)
    frame = click_frame(ctx, points)
    in_id = None if inside is None else _extra_click(ctx, inside, "inside")
    out_id = None if outside is None else _extra_click(ctx, outside, "outside")
    fs = feature_points(ctx, frame, depth=prm.fs_depth)
    near_r = max(prm.region_scale * frame.r + prm.region_pad_mm, prm.region_min_mm)
    bs, lingual = background_points(ctx, frame, fs, radius=near_r - 2.0 * ctx.median_edge)
    nb = np.setdiff1d(neighbour_points(ctx, frame, fs), np.union1d(fs, bs))
    if in_id is not None:
        fs = np.union1d(fs, [in_id])
        bs, nb = bs[bs != in_id], nb[nb != in_id]
    if out_id is not None:
        fs = fs[fs != out_id]
    t = lap("constraints", t)

    centre = ctx.vertices[fs].mean(axis=0)
    # paper 001's sphere: centre at the FS mean, radius the mean distance to the BS
    paper_radius = (
        float(np.linalg.norm(ctx.vertices[bs] - centre, axis=1).mean()) if bs.size else float("nan")
    )
    # the solve region: a ball about a tooth's size around the clicks, centred a little
    # below the cusp tips (a tooth hangs down from them); constraints beyond it are
    # replaced by its rim, held at 0
    solve_c = centre - prm.region_drop_mm * ctx.occlusal
    solve_r = max(near_r, float(np.linalg.norm(frame.points - solve_c, axis=1).max()) + 1.0)
    lim = solve_r - 2.0 * ctx.median_edge
    for k, pid in (("inside", in_id), ("outside", out_id)):
        if pid is not None and np.linalg.norm(ctx.vertices[pid] - solve_c) >= lim:
            if k == "inside":
                raise ClickError(
                    "the inside click is "
                    f"{np.linalg.norm(ctx.vertices[pid] - frame.mid):.1f} mm from the "
                    "clicks' midpoint, beyond the tooth they enclose: click on that tooth"
                )
            out_id = None  # beyond the region: outside the tooth anyway
    keep = np.linalg.norm(ctx.vertices[bs] - solve_c, axis=1) < lim
    keep_nb = np.linalg.norm(ctx.vertices[nb] - solve_c, axis=1) < lim
    bs, lingual, nb = bs[keep], lingual[keep], nb[keep_nb]
    if out_id is not None:
        nb = np.union1d(nb, [out_id])
    cons = np.concatenate([frame.ids, fs, bs, nb])
    region = np.sort(np.asarray(ctx.kdtree().query_ball_point(solve_c, r=solve_r), dtype=np.int64))
    # loops are extracted inside the sphere; with the rim held at 0 a loop closes
    # before the rim, so the sphere reaches to just inside it (paper 001's radius,
    # measured from the cusp tips, is shorter than a lower incisor)
    radius = lim
    inside_mask = np.linalg.norm(ctx.vertices[region] - solve_c, axis=1) <= radius
    lm = local_mesh(
        ctx.faces, ctx.topology().edges, region, inside_mask, ctx.border(), len(ctx.vertices)
    )
    # the region's rim and the scan border in it are background too: the sphere holds
    # the tooth, so whatever lies beyond 1.25 radii is gum or another tooth
    bd = np.setdiff1d(region[lm.rim], cons)
    t = lap("region", t)

    pos = np.full(len(ctx.vertices), -1, dtype=np.int64)
    pos[region] = np.arange(len(region))
    vloc = ctx.vertices[region]
    crease = ctx.crease[region]
    top = float(ctx.heights()[fs].max())
    auto_member = _auto_member(ctx, region, fs, frame)
    in_loc = None if in_id is None else int(pos[in_id])
    out_loc = None if out_id is None else int(pos[out_id])
    no_loop = PartitionError(
        "the partition did not close a loop around the tooth inside the local sphere "
        f"(radius {radius:.1f} mm): check that the clicks sit in the two gaps either "
        "side of one tooth"
    )
    coarse = bool(prm.coarse_mm and ctx.median_edge < 0.6 * prm.coarse_mm)
    if coarse:
        # the 1 mm inward reach was chosen on 0.8 mm edges; a loop carried from the voxel
        # clusters to a finer mesh needs the full band to reach its crease (measured: 256k,
        # 10 um noise, 035_U mean IoU 0.930 against 0.946 at 16k)
        prm = dataclasses.replace(prm, snap_inward_mm=None)
    if coarse:
        cluster, vc, fc = cluster_mesh(vloc, lm.tri, prm.coarse_mm)
        Lc, _ = damped_laplacian(vc, fc, f_s=prm.f_s, f_l=prm.f_l, lam=prm.lam)
        lmc = _coarse_local_mesh(lm, cluster, vc, fc, solve_c, radius)
        cnt = np.maximum(np.bincount(cluster, minlength=len(vc)), 1)
        crease_c = np.bincount(cluster, weights=crease, minlength=len(vc)) / cnt
    graph: Any = None

    def solve(zero: np.ndarray) -> tuple[np.ndarray, list[Any]]:
        """Field and loops (on the working mesh's local vertices) for these 0-constraints."""
        c_ids = np.concatenate([frame.ids, fs, zero])
        vals = np.concatenate([np.full(2, 0.5), np.ones(len(fs)), np.zeros(len(zero))])
        outside_l = pos[np.setdiff1d(zero, region[lm.rim])]
        if coarse:
            phi_c = solve_local_field(
                Lc, np.arange(len(vc)), cluster[pos[c_ids]], vals, weight=prm.weight
            )
            lps = candidate_loops(
                lmc, vc, phi_c, cluster[pos[fs]], cluster[outside_l], crease=crease_c
            )
            # the candidates, carried to the fine vertices, are snapped and voted on there
            return phi_c[cluster], [
                dataclasses.replace(lp, member=lp.member[cluster]) for lp in lps
            ]
        phi_f = solve_local_field(L, region, c_ids, vals, weight=prm.weight)
        return phi_f, candidate_loops(lm, vloc, phi_f, pos[fs], outside_l, crease=crease)

    cap = int(
        prm.max_snaps if (not coarse and len(region) <= prm.large_region) else prm.max_snaps_large
    )
    judged: list[tuple[Any, np.ndarray, float, np.ndarray, Any, list[str], int]] = []

    def judge(lps: list[Any], attempt: int) -> None:
        nonlocal graph
        cands, graph = _vote(lm, vloc, crease, lps, prm, cap, graph)
        for lp, faces_in, vote in cands:
            mem = _members_of(lm, vloc, faces_in, lp.member)
            feat = candidate_features(
                vloc,
                lm.tri,
                mem,
                faces_in,
                graph,
                crease,
                frame,
                top,
                auto_member=auto_member,
                inside_loc=in_loc,
                outside_loc=out_loc,
            )
            judged.append(
                (lp, faces_in, vote, mem, feat, check_candidate(feat, prm.limits), attempt)
            )

    zero = np.concatenate([bs, nb, bd])
    phi, loops = solve(zero)
    t = lap("solve", t)
    if loops:
        judge(loops, 1)
    attempts = 1
    span = 2.0 * frame.r

    def score(j: tuple[Any, ...]) -> float:
        return predicted_iou(j[4], j[2], j[0].level, j[6], span)

    def rank_best(pool: list[Any]) -> Any:
        # the third click and the automatic tooth are hard constraints; the rest is ranked
        ok = [j for j in pool if not set(j[5]) & _HARD_CHECKS]
        return max(ok or pool, key=score)

    # the ranking weights were fitted on 16k-face scans (0.8 mm edges); on finer scans (the
    # field on voxel clusters) the curvature terms (vote, ridge) lie outside what they
    # were fitted on (a 256k scan with 10 um noise: mean IoU 0.88 against 0.95 at 16k), so
    # there the limits decide as before
    ranked = prm.rank and not coarse
    if ranked:
        first = rank_best(judged) if judged else None
        need_more = (
            first is None or bool(set(first[5]) & _HARD_CHECKS) or score(first) < prm.rank_second
        )
    else:
        need_more = not any(not j[5] for j in judged)
    if prm.checks and need_more:
        # nothing passes: more background (the neighbours' crowns down to the gum, the
        # gum under the clicks) and solve again
        more = np.setdiff1d(
            _more_background(ctx, frame, fs, region, lm, solve_c, lim), np.union1d(fs, zero)
        )
        # the first candidates grown by a wider snap, the neighbours held off (a tooth the
        # field only reached the top of)
        stop = pos[np.concatenate([bs, nb])]
        firsts = sorted(judged, key=lambda j: -j[2])[: prm.max_grow]
        for lp, _faces, _v, mem0, _f, _fl, _a in firsts:
            grown = _grown_faces(crease, lm, vloc, mem0, stop, prm.grow_band_mm, graph)
            if grown.sum() == 0:
                continue
            cut = grown[graph.fa] != grown[graph.fb]
            arc_len = np.linalg.norm(vloc[graph.ea[cut]] - vloc[graph.eb[cut]], axis=1)
            conc = np.maximum(-crease, 0.0)
            post = float(
                (arc_len * 0.5 * (conc[graph.ea[cut]] + conc[graph.eb[cut]])).sum()
                / max(arc_len.sum(), 1e-12)
            )
            mem = _members_of(lm, vloc, grown, lp.member)
            feat = candidate_features(
                vloc,
                lm.tri,
                mem,
                grown,
                graph,
                crease,
                frame,
                top,
                auto_member=auto_member,
                inside_loc=in_loc,
                outside_loc=out_loc,
            )
            judged.append(
                (lp, grown, lp.concavity + post, mem, feat, check_candidate(feat, prm.limits), 3)
            )
        # ... and more feature points: the crown's sides between the clicks, down to 3 mm
        # below the top (a narrow incisor the field barely reached below its edge)
        more_fs = (
            _more_features(ctx, frame, fs, region, top)
            if prm.more_features
            else np.zeros(0, np.int64)
        )
        more_fs = np.setdiff1d(more_fs, np.concatenate([zero, more]))
        if more.size or more_fs.size:
            fs_saved = fs
            fs = np.union1d(fs, more_fs)
            phi2, loops2 = solve(np.concatenate([zero, more]))
            fs = fs_saved
            attempts = 2
            if loops2:
                judge(loops2, 2)
                if not loops:
                    phi, loops = phi2, loops2
    if not judged:
        raise no_loop
    t = lap("checks", t)
    if prm.checks and ranked:
        best_j = rank_best(judged)
    elif prm.checks:
        passing = [j for j in judged if not j[5]]
        if passing:
            # the largest passing candidate whose vote is within vote_slack of the best
            top_vote = max(j[2] for j in passing)
            best_j = max(
                (j for j in passing if j[2] >= top_vote - prm.vote_slack),
                key=lambda j: j[4].area_mm2,
            )
        else:  # the one that fails fewest checks, then the best vote
            best_j = max(judged, key=lambda j: (-len(j[5]), j[2]))
    else:
        best_j = max(judged[: len(judged)], key=lambda j: j[2])
    best, best_faces, _vote_val, member_local, feat, failed, _att = best_j
    assert graph is not None
    if prm.snap:
        boundary = _edge_boundary(graph, best_faces, vloc)
    else:
        boundary, closed = order_loop(best)
        if not closed:
            raise PartitionError(
                "the chosen tooth boundary does not close; try clicking deeper in the gaps"
            )
    if len(boundary) < 3:
        raise PartitionError("the tooth boundary does not close; try clicking deeper in the gaps")
    confidence = confidence_of(feat, failed, prm.limits)
    refined = False
    if refine_lingual:
        from toothseg.interactive.lingual import refine_lingual_boundary

        lbs = bs[lingual]
        if lbs.size == 0:  # the paper's lingual points fell outside the region: its lingual rim
            rim_ids = region[lm.rim]
            lr = frame.local(ctx.vertices[rim_ids])
            lbs = rim_ids[(lr[:, 1] > frame.r) & (np.abs(lr[:, 0]) < frame.r)]
        res = refine_lingual_boundary(ctx, lm, vloc, member_local, boundary, lbs, pos[fs])
        if res is not None:
            boundary, member_local = res
            refined = True
    t = lap("loops", t)

    member = np.zeros(len(ctx.vertices), dtype=bool)
    member[region[member_local]] = True
    vm = ctx.vertex_map[member]
    vertices = np.sort(vm[vm >= 0])
    fdi = _suggest_fdi(ctx, member)
    lap("cut", t)
    elapsed = (time.perf_counter() - t0) * 1e3
    return Partition(
        boundary=boundary,
        vertices=vertices,
        fdi=fdi,
        elapsed_ms=elapsed,
        level=best.level,
        refined_lingual=refined,
        confidence=confidence,
        checks_failed=list(failed),
        work_member=member,
        work_field={
            "ids": region,
            "phi": phi,
            "fs": fs,
            "bs": bs,
            "nb": nb,
            "radius": radius,
            "paper_radius": paper_radius,
            "centre": centre,
            "loops": loops,
            "attempts": attempts,
            "candidates": [(j[0].level, j[2], j[3], j[4], j[5], j[6]) for j in judged],
        },
        timings_ms=tm,
    )


def _auto_member(
    ctx: PartitionContext, region: np.ndarray, fs: np.ndarray, frame: Any
) -> np.ndarray | None:
    """(r,) bool the automatic segmentation's tooth under the clicks, on the region (None: none).

    That tooth is the automatic label most of the feature points carry (the clicks
    themselves sit in the gaps, on the boundary between two labels).
    """
    auto = ctx.auto_labels
    if auto is None:
        return None
    lab = auto[fs]
    lab = lab[lab > 0]
    if lab.size < max(3, fs.size // 3):
        return None
    vals, cnt = np.unique(lab, return_counts=True)
    tooth = int(vals[np.argmax(cnt)])
    mem = auto[region] == tooth
    return mem if mem.any() else None


def _more_features(
    ctx: PartitionContext, frame: Any, fs: np.ndarray, region: np.ndarray, top: float
) -> np.ndarray:
    """More 1-points for a second solve: the crown's sides between the clicks.

    Region vertices within ``0.4 r`` of the clicks' midpoint along the arch, no further
    across it than the feature points reach plus 3 mm, from 0.5 mm to 3 mm below the
    crown's top and no lower than 1 mm under the lower click.  At most 40, spread out.
    """
    loc = frame.local(ctx.vertices[region])
    h = ctx.heights()[region]
    lf = frame.local(ctx.vertices[fs])
    y_lo, y_hi = float(lf[:, 1].min()) - 3.0, float(lf[:, 1].max()) + 3.0
    floor = max(top - 3.0, float((frame.points @ frame.z).min()) - 1.0)
    sel = (np.abs(loc[:, 0]) < 0.4 * frame.r) & (loc[:, 1] > y_lo) & (loc[:, 1] < y_hi)
    sel &= (h <= top - 0.5) & (h >= floor)
    idx = np.flatnonzero(sel)
    if idx.size > 40:
        idx = idx[np.linspace(0, idx.size - 1, 40).round().astype(int)]
    return region[idx]


def _more_background(
    ctx: PartitionContext,
    frame: Any,
    fs: np.ndarray,
    region: np.ndarray,
    lm: Any,
    solve_c: np.ndarray,
    lim: float,
) -> np.ndarray:
    """More 0-points for a second solve: the gum and the neighbours around the tooth.

    Vertices of the region, in the extraction sphere, that lie either beyond the
    clicks along the arch (more than ``0.25 r`` past each, the neighbours' sides down to
    the gum), or further across the arch than the crown reaches and deeper than the
    lowest feature point by more than the crown's half width (the gum's bottom).
    At most 60, spread out.
    """
    loc = frame.local(ctx.vertices[region])
    ok = lm.inside & ~lm.rim
    ok &= np.linalg.norm(ctx.vertices[region] - solve_c, axis=1) < lim - 1.0
    lf = frame.local(ctx.vertices[fs])
    y_lo, y_hi = float(lf[:, 1].min()), float(lf[:, 1].max())
    z_lo = float(lf[:, 2].min())
    beyond = (
        (np.abs(loc[:, 0]) > 1.25 * frame.r) & (loc[:, 1] > y_lo - 1.0) & (loc[:, 1] < y_hi + 1.0)
    )
    deep = loc[:, 2] < z_lo - max(frame.r, 3.0) - 4.0
    sel = np.flatnonzero(ok & (beyond | deep))
    if sel.size > 60:
        sel = sel[np.linspace(0, sel.size - 1, 60).round().astype(int)]
    return region[sel]


def merge_labels(
    n_vertices: int,
    teeth: list[tuple[int, Any]],
    base: np.ndarray | None = None,
) -> np.ndarray:
    """Merge interactive teeth into a labelling, without overlaps.

    Each interactive tooth replaces the base labelling's tooth of the same FDI
    number (which is cleared first) and overwrites whatever else lies under it.

    Parameters
    ----------
    n_vertices : int
    teeth : list of (fdi, vertex ids)
    base : (n,) int, optional
        Automatic labels; all gum when omitted.

    Returns
    -------
    (n,) int32

    Raises
    ------
    ToothSegError
        A bad FDI number, a vertex id out of range, one FDI number given twice, or
        two interactive teeth sharing vertices.
    """
    from toothseg.auto.fdi import valid_fdi_codes

    valid = valid_fdi_codes("upper") | valid_fdi_codes("lower")
    out = np.zeros(n_vertices, np.int32) if base is None else np.asarray(base, np.int32).copy()
    if out.shape != (n_vertices,):
        raise ToothSegError(f"base labels must have {n_vertices} entries, got {out.shape}")
    owner = np.zeros(n_vertices, np.int32)
    seen: set[int] = set()
    for fdi, ids in teeth:
        fdi = int(fdi)
        if fdi not in valid:
            raise ToothSegError(f"{fdi} is not an FDI tooth number (11-18, 21-28, 31-38, 41-48)")
        if fdi in seen:
            raise ToothSegError(f"tooth {fdi} is given twice")
        seen.add(fdi)
        idx = np.asarray(ids, dtype=np.int64).ravel()
        if idx.size and (idx.min() < 0 or idx.max() >= n_vertices):
            raise ToothSegError(f"tooth {fdi}: vertex ids must lie in [0, {n_vertices - 1}]")
        clash = owner[idx]
        if (clash > 0).any():
            other = int(clash[clash > 0][0])
            raise ToothSegError(
                f"teeth {other} and {fdi} overlap on {int((clash > 0).sum())} vertices; "
                "partition them again or drop one"
            )
        owner[idx] = fdi
    for fdi in seen:
        out[out == fdi] = 0
    hit = owner > 0
    out[hit] = owner[hit]
    return out
