"""Constraint points of the tooth-target field (paper 001 §3.2 and §4.2).

* US: the two clicks, snapped to the mesh, at 0.5.
* FS: cusp / incisal-edge points of the target tooth at 1: the feature candidates
  and the highest points whose projections on the occlusal plane lie in the disc
  spanned by the two projected clicks.
* BS: at 0, where lines through the projected feature points, perpendicular to the
  click segment and pushed ``D = 2H/3`` toward the base, meet the scan: the first
  surface on the lingual and on the buccal side.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from toothseg.errors import ClickError, PartitionError
from toothseg.interactive.context import PartitionContext

__all__ = [
    "ClickFrame",
    "click_frame",
    "feature_points",
    "background_points",
    "neighbour_points",
    "MAX_TOOTH_WIDTH_MM",
]

#: no tooth is wider than this (mm); clicks further apart are refused
MAX_TOOTH_WIDTH_MM = 16.0
#: no tooth is narrower than this (mm)
MIN_TOOTH_WIDTH_MM = 2.0
#: the click segment must run within this angle of the arch (degrees)
MAX_ARCH_ANGLE_DEG = 65.0
#: BS lines are pushed this fraction of the model height below the occlusal plane (§4.2)
BS_DEPTH_FRACTION = 2.0 / 3.0
#: at most this many FS points (a spread-out subset beyond)
MAX_FS = 40


@dataclass
class ClickFrame:
    """The two clicks and the local frame they define.

    Attributes
    ----------
    points : (2, 3) float64
        The clicks as given.
    ids : (2,) int64
        Nearest working vertices.
    x, y, z : (3,) float64
        Unit axes: ``x`` along the projected click segment, ``z`` the occlusal
        normal, ``y = z × x`` turned to point lingually (toward the arch centre).
    mid : (3,) float64
        Midpoint of the clicks.
    r : float
        Half the click distance in the occlusal plane (mm).
    """

    points: np.ndarray
    ids: np.ndarray
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    mid: np.ndarray
    r: float

    def local(self, p: np.ndarray) -> np.ndarray:
        """(k, 3) coordinates ``(x, y, z)`` of points relative to ``mid``."""
        d = np.asarray(p, dtype=np.float64) - self.mid
        return np.stack([d @ self.x, d @ self.y, d @ self.z], axis=-1)


def _arch_tangent(
    ctx: PartitionContext, mid: np.ndarray, z: np.ndarray, radius: float
) -> np.ndarray | None:
    """Principal direction (in the occlusal plane) of the feature points around ``mid``."""
    if ctx.features.size < 3:
        return None
    p = ctx.vertices[ctx.features] - mid
    p = p - np.outer(p @ z, z)
    near = np.einsum("ij,ij->i", p, p) < radius * radius
    if near.sum() < 3:
        return None
    q = p[near]
    q = q - q.mean(0)
    w, vec = np.linalg.eigh(q.T @ q)
    if w[2] < 2.0 * w[1]:  # no clear direction
        return None
    return np.asarray(vec[:, 2])


def click_frame(ctx: PartitionContext, points: np.ndarray) -> ClickFrame:
    """Snap and check the two clicks, and build their frame.

    Parameters
    ----------
    ctx : PartitionContext
    points : (2, 3) float

    Raises
    ------
    ClickError
        Not two finite 3D points; a click off the mesh; clicks further apart than
        any tooth (or closer than any); both clicks on the same side of a tooth
        (the segment runs across the arch instead of along it).
    """
    try:
        p = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        raise ClickError("points must be two [x, y, z] triples") from None
    if p.shape != (2, 3) or not np.isfinite(p).all():
        raise ClickError(f"points must be two finite [x, y, z] triples, got shape {p.shape}")
    dist, ids = ctx.kdtree().query(p)
    tol = max(0.5, 1.5 * ctx.median_edge)
    for k in range(2):
        if dist[k] > tol:
            raise ClickError(
                f"click {k + 1} at {p[k].round(3).tolist()} is off the mesh: "
                f"{dist[k]:.2f} mm from the nearest vertex (tolerance {tol:.2f} mm)"
            )
    z = ctx.occlusal
    d = p[1] - p[0]
    dxy = d - (d @ z) * z
    span = float(np.linalg.norm(d))
    if span > MAX_TOOTH_WIDTH_MM:
        raise ClickError(
            f"the clicks are {span:.1f} mm apart, further than any tooth is wide "
            f"({MAX_TOOTH_WIDTH_MM:.0f} mm): click the two gaps either side of one tooth"
        )
    if float(np.linalg.norm(dxy)) < MIN_TOOTH_WIDTH_MM:
        raise ClickError(
            f"the clicks are {float(np.linalg.norm(dxy)):.1f} mm apart across the "
            "occlusal plane, closer "
            f"than any tooth is wide ({MIN_TOOTH_WIDTH_MM:.0f} mm): click the two gaps "
            "either side of one tooth"
        )
    x = dxy / np.linalg.norm(dxy)
    mid = 0.5 * (p[0] + p[1])
    radial = ctx.arch_centre - mid
    radial = radial - (radial @ z) * z
    tangent = _arch_tangent(ctx, mid, z, radius=max(12.0, 2.5 * float(np.linalg.norm(dxy))))
    if tangent is None and np.linalg.norm(radial) > 1e-6:
        rr = radial / np.linalg.norm(radial)
        tangent = np.cross(z, rr)
    if tangent is not None:
        cosang = abs(float(x @ tangent))
        if cosang < np.cos(np.radians(MAX_ARCH_ANGLE_DEG)):
            raise ClickError(
                f"both clicks lie on the same side of a tooth: their segment runs "
                f"{np.degrees(np.arccos(min(cosang, 1.0))):.0f} deg across the arch; click the two "
                "interproximal gaps either side of the tooth (mesial and distal)"
            )
    y = np.cross(z, x)
    if float(y @ radial) < 0:
        y = -y
    return ClickFrame(
        points=p,
        ids=np.asarray(ids, np.int64),
        x=x,
        y=y,
        z=z,
        mid=mid,
        r=0.5 * float(np.linalg.norm(dxy)),
    )


def feature_points(ctx: PartitionContext, frame: ClickFrame, depth: float = 0.25) -> np.ndarray:
    """FS: working vertex ids of cusp / incisal-edge points of the target tooth.

    The highest points in the disc of radius ``0.6 r`` between the clicks, down to
    ``depth * r`` (clipped to 0.5–1.5 mm... ``depth`` scales it) below the top, and
    the feature candidates in the disc of radius ``0.7 r``.

    Raises
    ------
    PartitionError
        No part of the mesh lies between the clicks.
    """
    r = frame.r
    kd = ctx.kdtree()
    h = ctx.heights()
    # every vertex whose projection may fall in the disc: a ball big enough for the height
    cand = np.asarray(
        kd.query_ball_point(frame.mid, r=float(np.hypot(r, ctx.height)) + 1.0), np.int64
    )
    if cand.size == 0:
        raise PartitionError("no mesh between the clicks")
    loc = frame.local(ctx.vertices[cand])
    rho = np.hypot(loc[:, 0], loc[:, 1])
    disc = cand[rho < 0.6 * r]
    if disc.size == 0:
        raise PartitionError("no mesh between the clicks")
    top = float(h[disc].max())
    delta = float(np.clip(depth * r, 0.5, 6.0 * depth))
    fs = disc[h[disc] >= top - delta]
    feats = ctx.features
    if feats.size:
        lf = frame.local(ctx.vertices[feats])
        inside = np.hypot(lf[:, 0], lf[:, 1]) < 0.7 * r
        # a cusp of this tooth stands near the top of the disc, not down on the gum
        inside &= h[feats] >= top - 2.5 * delta
        fs = np.union1d(fs, feats[inside])
    if fs.size > MAX_FS:
        order = np.argsort(-h[fs], kind="stable")
        fs = np.sort(fs[order[np.linspace(0, fs.size - 1, MAX_FS).round().astype(int)]])
    result: np.ndarray = fs.astype(np.int64)
    return result


def _line_hits(
    ctx: PartitionContext, frame: ClickFrame, xk: float, zk: float, slab: np.ndarray
) -> np.ndarray:
    """(q, 2): ``(y, face)`` where the line ``x = xk, z = zk`` (along ``y``) meets ``slab``."""
    f = ctx.faces[slab]
    loc = frame.local(ctx.vertices[f.ravel()]).reshape(-1, 3, 3)
    ax, az = loc[:, :, 0], loc[:, :, 2]
    # barycentric coordinates of (xk, zk) in the (x, z) projection of each face
    x0, x1, x2 = ax[:, 0], ax[:, 1], ax[:, 2]
    z0, z1, z2 = az[:, 0], az[:, 1], az[:, 2]
    det = (x1 - x0) * (z2 - z0) - (x2 - x0) * (z1 - z0)
    ok = np.abs(det) > 1e-12
    det = np.where(ok, det, 1.0)
    b1 = ((xk - x0) * (z2 - z0) - (x2 - x0) * (zk - z0)) / det
    b2 = ((x1 - x0) * (zk - z0) - (xk - x0) * (z1 - z0)) / det
    b0 = 1.0 - b1 - b2
    hit = ok & (b0 >= 0) & (b1 >= 0) & (b2 >= 0)
    ay = loc[:, :, 1]
    yy = b0 * ay[:, 0] + b1 * ay[:, 1] + b2 * ay[:, 2]
    return np.stack([yy[hit], slab[hit].astype(np.float64)], axis=1)


def background_points(
    ctx: PartitionContext, frame: ClickFrame, fs: np.ndarray, radius: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """BS: working vertex ids around the tooth, and which of them are lingual.

    ``H`` is the model's height where the tooth stands: from the occlusal plane to
    the lowest point within ``radius`` of the clicks' midpoint (the whole model when
    ``radius`` is None), so the points land in the region the field is solved on.

    Returns
    -------
    bs : (b,) int64
    lingual : (b,) bool

    Both are empty when no line meets the scan within reach.
    """
    lf = frame.local(ctx.vertices[fs])
    xs = np.unique(np.round(np.quantile(lf[:, 0], [0.15, 0.5, 0.85]), 3))
    y_ref = float(np.median(lf[:, 1]))
    if radius is None:
        pool = np.arange(len(ctx.vertices))
    else:  # only what the solve region can hold matters
        pool = np.asarray(ctx.kdtree().query_ball_point(frame.mid, r=radius + 2.0), np.int64)
    allloc = frame.local(ctx.vertices[pool])
    h_mid = float(frame.mid @ frame.z)
    z_top, height = ctx.z_top, ctx.height
    if radius is not None:
        near_ids = np.asarray(ctx.kdtree().query_ball_point(frame.mid, r=radius), np.int64)
        if near_ids.size:
            hh = ctx.heights()[near_ids]
            z_top = float(min(ctx.z_top, hh.max()))
            height = max(z_top - float(hh.min()), 1e-6)
    # a background point stands clear of the crown: at least this far across the arch
    clear = max(1.1 * frame.r, 3.5) + 2.0
    # ... and not across the arch (a lower jaw has no floor under the tongue)
    reach = 10.0
    found: dict[bool, list[int]] = {True: [], False: []}
    band = 3.0 * ctx.median_edge
    xslab = {float(xk): np.abs(allloc[:, 0] - xk) < band for xk in xs}
    for xk in xs:
        todo = {True, False}
        # from 2H/3 below the occlusal plane (§4.2) upward, until the line meets the scan
        for frac in (1.0, 0.85, 0.7, 0.55, 0.45):
            if not todo:
                break
            zk = (z_top - BS_DEPTH_FRACTION * frac * height) - h_mid
            near = pool[xslab[float(xk)] & (np.abs(allloc[:, 2] - zk) < band)]
            if near.size == 0:
                continue
            faces = np.unique(ctx.vertex_faces()[near].indices)
            hits = _line_hits(ctx, frame, float(xk), float(zk), faces)
            for lingual in sorted(todo):
                off = hits[:, 0] - y_ref if lingual else y_ref - hits[:, 0]
                ok = (off >= clear) & (off <= clear + reach)
                if not ok.any():
                    continue
                k = int(np.flatnonzero(ok)[np.argmin(off[ok])])
                fv = ctx.faces[int(hits[k, 1])]
                p = frame.mid + float(xk) * frame.x + hits[k, 0] * frame.y + zk * frame.z
                found[lingual].append(
                    int(fv[np.argmin(np.linalg.norm(ctx.vertices[fv] - p, axis=1))])
                )
                todo.discard(lingual)
    for lingual in (True, False):  # last resort: the lowest vertex clear of the crown on that side
        if not found[lingual]:
            off = (allloc[:, 1] - y_ref) if lingual else (y_ref - allloc[:, 1])
            sel = (np.abs(allloc[:, 0]) < frame.r) & (off >= clear) & (off < clear + reach)
            idx = np.flatnonzero(sel)
            if idx.size:
                found[lingual].append(int(pool[idx[np.argmin(allloc[idx, 2])]]))
    bs = np.array(found[True] + found[False], dtype=np.int64)
    lingual_mask = np.array([True] * len(found[True]) + [False] * len(found[False]), dtype=bool)
    if bs.size == 0:  # none within reach: the solve region's rim (held at 0) stands in
        return bs, lingual_mask
    bs, first = np.unique(bs, return_index=True)
    return bs, lingual_mask[first]


def neighbour_points(ctx: PartitionContext, frame: ClickFrame, fs: np.ndarray) -> np.ndarray:
    """More BS: the crown tops of the neighbouring teeth, beyond each click along the arch.

    Without them nothing holds the neighbours at 0 and the field, damped in the
    interproximal creases but not stopped, spreads along the arch.  Up to ten points
    per side, spread over the neighbour's crown: 1–7 mm beyond the click, within the
    crown's band across the arch, in the top 1.5 mm of what stands there (and no
    more than 6 mm below the target's top).

    Returns
    -------
    (q,) int64
        Possibly empty (a last molar has no distal neighbour).
    """
    h = ctx.heights()
    top = float(h[fs].max())
    y_ref = float(np.median(frame.local(ctx.vertices[fs])[:, 1]))
    cand = np.asarray(ctx.kdtree().query_ball_point(frame.mid, r=frame.r + 8.0 + 3.0), np.int64)
    if cand.size == 0:
        return np.zeros(0, np.int64)
    loc = frame.local(ctx.vertices[cand])
    out = []
    for sign in (-1.0, 1.0):
        beyond = sign * loc[:, 0] - frame.r
        sel = (beyond > 1.0) & (beyond < 7.0) & (np.abs(loc[:, 1] - y_ref) < max(frame.r, 3.0))
        sel &= h[cand] >= top - 6.0
        idx = cand[sel]
        if idx.size:
            idx = idx[h[idx] >= h[idx].max() - 1.5]  # the neighbour's own crown top
            order = idx[np.argsort(-h[idx], kind="stable")]
            keep = order[np.linspace(0, len(order) - 1, min(10, len(order))).round().astype(int)]
            out.extend(keep.tolist())
    return np.unique(np.asarray(out, dtype=np.int64))
