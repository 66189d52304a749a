"""Interactive two-click tooth partition by a tooth-target harmonic field (paper 001).

>>> ctx = prepare_partition("scan.ply")                          # once per mesh
>>> part = partition_tooth(ctx, [[x0, y0, z0], [x1, y1, z1]])    # per click pair
>>> part.to_dict()   # {"boundary": [[x, y, z], ...], "vertices": [...], "fdi": 36, "elapsed_ms": 41.2}

Per click pair: snap and check the clicks; find the feature (FS) points on the
tooth and the background points around it (paper 001's BS lines, the crowns of the
two neighbours, the scan border and the rim of the local region); solve the
damped harmonic field on that region (on ~0.8 mm voxel clusters for finer scans);
extract the closed iso-loops of nine levels; snap each distinct candidate onto the
curvature crease with the automatic pipeline's dual-graph min-cut; vote by the
concavity along the loop before and after the snap.  Optionally the lingual part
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
        How far (mm) that cut may move the loop, outward and inward.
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
        }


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
    crease: np.ndarray, lm: Any, vloc: np.ndarray, member: np.ndarray, band_mm: float, graph: Any
) -> np.ndarray:
    """(q,) int32 face labels (1 = tooth) after the automatic pipeline's dual-graph min-cut.

    ``crease`` : (r,) float64 — mean curvature of the local vertices.
    """
    from toothseg.auto.refine import refine_faces

    flab = (member[lm.tri].sum(axis=1) >= 2).astype(np.int32)
    if flab.sum() == 0:
        return flab
    return np.asarray(refine_faces(
        vloc, lm.tri, flab, crease, band_mm=band_mm, inward_mm=band_mm, on="faces", graph=graph
    ))


def _vote(
    lm: Any, vloc: np.ndarray, crease: np.ndarray, loops: list[Any], prm: PartitionParams, cap: int
) -> tuple[Any, np.ndarray, Any]:
    """The vote over candidate loops: ``(best loop, its snapped tooth faces, dual graph)``.

    Every segment of a loop votes with its length times the crease's concavity there.
    Each distinct candidate (at most ``cap``, the most concave) is also moved onto the
    crease by the snap, and the concavity along the snapped boundary is added: the
    loop whose snapped version runs in creases all the way round wins
    (benchmarks/results/partition.md compares the votes).
    """
    from toothseg.geometry.topology import dual_graph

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
        distinct = sorted(sorted(distinct, key=lambda lp: -lp.concavity)[:cap], key=lambda lp: lp.level)
    best, best_faces, best_score = distinct[0], None, -np.inf
    for lp in distinct:
        snapped = _snap_faces(crease, lm, vloc, lp.member, prm.snap_band_mm, graph)
        cut = snapped[graph.fa] != snapped[graph.fb]
        post = float((arc_len[cut] * arc_conc[cut]).sum() / max(arc_len[cut].sum(), 1e-12))
        if lp.concavity + post > best_score:
            best_score, best, best_faces = lp.concavity + post, lp, snapped
    assert best_faces is not None
    return best, best_faces, graph


def _coarse_local_mesh(lm: Any, cluster: np.ndarray, vc: np.ndarray, fc: np.ndarray, centre: np.ndarray,
                       radius: float) -> Any:
    """The :class:`~toothseg.interactive.isoloops.LocalMesh` of the voxel-clustered region."""
    from toothseg.interactive.isoloops import LocalMesh

    nc = len(vc)
    e = np.concatenate([fc[:, [0, 1]], fc[:, [1, 2]], fc[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    rim = np.zeros(nc, bool)
    rim[cluster[lm.rim]] = True
    inside = np.linalg.norm(vc - centre, axis=1) <= radius
    return LocalMesh(ids=np.arange(nc), faces=np.arange(len(fc)), tri=fc, edges=e, rim=rim, inside=inside)


def _members_of(lm: Any, vloc: np.ndarray, faces_in: np.ndarray, fallback: np.ndarray) -> np.ndarray:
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
    for x, y in zip(a.tolist(), b.tolist(), strict=True):  # the loop's edges (hundreds), not the mesh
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


def partition_tooth(
    ctx: PartitionContext,
    points: Any,
    refine_lingual: bool = False,
    params: PartitionParams | None = None,
) -> Partition:
    """Cut one tooth off with two clicks at its interproximal gaps.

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

    Returns
    -------
    Partition

    Raises
    ------
    ClickError
        Clicks off the mesh, too far apart or too close, or on the same side.
    PartitionError
        The field has no iso-loop that closes around the tooth.
    """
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
    fs = feature_points(ctx, frame, depth=prm.fs_depth)
    near_r = max(prm.region_scale * frame.r + prm.region_pad_mm, prm.region_min_mm)
    bs, lingual = background_points(ctx, frame, fs, radius=near_r - 2.0 * ctx.median_edge)
    nb = np.setdiff1d(neighbour_points(ctx, frame, fs), np.union1d(fs, bs))
    t = lap("constraints", t)

    centre = ctx.vertices[fs].mean(axis=0)
    # paper 001's sphere: centre at the FS mean, radius the mean distance to the BS
    paper_radius = float(np.linalg.norm(ctx.vertices[bs] - centre, axis=1).mean()) if bs.size else float("nan")
    # the solve region: a ball about a tooth's size around the clicks, centred a little
    # below the cusp tips (a tooth hangs down from them); constraints beyond it are
    # replaced by its rim, held at 0
    solve_c = centre - prm.region_drop_mm * ctx.occlusal
    solve_r = max(near_r, float(np.linalg.norm(frame.points - solve_c, axis=1).max()) + 1.0)
    lim = solve_r - 2.0 * ctx.median_edge
    keep = np.linalg.norm(ctx.vertices[bs] - solve_c, axis=1) < lim
    keep_nb = np.linalg.norm(ctx.vertices[nb] - solve_c, axis=1) < lim
    bs, lingual, nb = bs[keep], lingual[keep], nb[keep_nb]
    cons = np.concatenate([frame.ids, fs, bs, nb])
    region = np.sort(np.asarray(ctx.kdtree().query_ball_point(solve_c, r=solve_r), dtype=np.int64))
    # loops are extracted inside the sphere; with the rim held at 0 a loop closes
    # before the rim, so the sphere reaches to just inside it (paper 001's radius,
    # measured from the cusp tips, is shorter than a lower incisor)
    radius = lim
    inside = np.linalg.norm(ctx.vertices[region] - solve_c, axis=1) <= radius
    lm = local_mesh(ctx.faces, ctx.topology().edges, region, inside, ctx.border(), len(ctx.vertices))
    # the region's rim and the scan border in it are background too: the sphere holds
    # the tooth, so whatever lies beyond 1.25 radii is gum or another tooth
    bd = np.setdiff1d(region[lm.rim], cons)
    t = lap("region", t)

    zero = np.concatenate([bs, nb, bd])
    cons = np.concatenate([frame.ids, fs, zero])
    vals = np.concatenate([np.full(2, 0.5), np.ones(len(fs)), np.zeros(len(zero))])
    pos = np.full(len(ctx.vertices), -1, dtype=np.int64)
    pos[region] = np.arange(len(region))
    vloc = ctx.vertices[region]
    crease = ctx.crease[region]
    outside = pos[np.concatenate([bs, nb])]
    no_loop = PartitionError(
        "the partition did not close a loop around the tooth inside the local sphere "
        f"(radius {radius:.1f} mm): check that the clicks sit in the two gaps either side of one tooth"
    )
    if prm.coarse_mm and ctx.median_edge < 0.6 * prm.coarse_mm:
        # fine scan: field, loops and vote on ~coarse_mm voxel clusters; then one snap
        # at full resolution places the boundary on the fine mesh's creases
        cluster, vc, fc = cluster_mesh(vloc, lm.tri, prm.coarse_mm)
        Lc, _ = damped_laplacian(vc, fc, f_s=prm.f_s, f_l=prm.f_l, lam=prm.lam)
        phi_c = solve_local_field(Lc, np.arange(len(vc)), cluster[pos[cons]], vals, weight=prm.weight)
        phi = phi_c[cluster]
        t = lap("solve", t)
        lmc = _coarse_local_mesh(lm, cluster, vc, fc, solve_c, radius)
        cnt = np.maximum(np.bincount(cluster, minlength=len(vc)), 1)
        crease_c = np.bincount(cluster, weights=crease, minlength=len(vc)) / cnt
        loops = candidate_loops(lmc, vc, phi_c, cluster[pos[fs]], cluster[outside], crease=crease_c)
        if not loops:
            raise no_loop
        # the candidates, carried to the fine vertices, are snapped and voted on there
        fine = [dataclasses.replace(lp, member=lp.member[cluster]) for lp in loops]
        if prm.snap:
            best, best_faces, graph = _vote(lm, vloc, crease, fine, prm, int(prm.max_snaps_large))
        else:
            from toothseg.geometry.topology import dual_graph

            best = max(fine, key=lambda lp: (lp.concavity, lp.score))
            graph = dual_graph(vloc, lm.tri)
            best_faces = (best.member[lm.tri].sum(axis=1) >= 2).astype(np.int32)
        member_local = _members_of(lm, vloc, best_faces, best.member)
        boundary = _edge_boundary(graph, best_faces, vloc)
    else:
        phi = solve_local_field(L, region, cons, vals, weight=prm.weight)
        t = lap("solve", t)
        loops = candidate_loops(lm, vloc, phi, pos[fs], outside, crease=crease)
        if not loops:
            raise no_loop
        if prm.snap:
            cap = int(prm.max_snaps if len(region) <= prm.large_region else prm.max_snaps_large)
            best, best_faces, graph = _vote(lm, vloc, crease, loops, prm, cap)
            member_local = _members_of(lm, vloc, best_faces, best.member)
            boundary = _edge_boundary(graph, best_faces, vloc)
        else:
            best = max(loops, key=lambda lp: (lp.concavity, lp.score))
            boundary, closed = order_loop(best)
            if not closed:
                raise PartitionError("the chosen tooth boundary does not close; try clicking deeper in the gaps")
            member_local = best.member
    if len(boundary) < 3:
        raise PartitionError("the tooth boundary does not close; try clicking deeper in the gaps")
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
        work_member=member,
        work_field={"ids": region, "phi": phi, "fs": fs, "bs": bs, "nb": nb, "radius": radius, "paper_radius": paper_radius, "centre": centre,
                    "loops": loops},
        timings_ms=tm,
    )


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
