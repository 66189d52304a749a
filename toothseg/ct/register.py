"""Similarity registration of CT teeth to an intraoral scan (paper 002 §3.3, Eq. 7).

x_opt = s R x_ct + t, seven degrees of freedom, from any starting pose:

1. **Global start.** Without landmarks, hypotheses come from the principal axes of the
   CT crown points and of the optical scan: the smallest axis is the occlusal direction
   (both are flat arches), both of its signs, and 12 turns of 30° about it, so a nearly
   round arch (two close eigenvalues) is covered too. Every hypothesis is tried on a coarse
   copy of the scan (one point per 1 mm voxel, :func:`voxel_subsample`) with 600 random
   crown points: a short trimmed point-to-point ICP (Umeyama similarity, the closest 70 %
   of pairs, stopped when no point moves by 1 µm) and a short point-to-plane ICP, ranked by
   the points within 0.5 mm of the coarse surface; both ICPs are rigid there (the scale, a
   few per cent, is left to the refinement, so a wrong start cannot grow into a fit). The
   best 6 get a short point-to-plane ICP on the full scan (1200 points); the two with the
   most points within 0.5 mm get the full refinement, and the inlier test picks; when
   neither passes, the next 6 starts are tried (``max_starts``, 12); with ``tilts_deg``
   every hypothesis is also tilted by those angles about the crown points' first and
   second axes (complete_teeth's last round: a scan's gum and palate can tilt its smallest
   axis by 15° from the crowns'). (Far
   from the scan, a nearest-neighbour query in a k-d tree of the full 100k-700k vertices
   visits most of the tree; on the coarse copy it costs a few per cent of that.) Landmark pairs
   (``--landmarks``), when given, replace the hypotheses by their Umeyama fit.
2. **Refinement.** Trimmed point-to-plane ICP with scale on up to 6000 random crown points
   (new ones every iteration), pairs kept when closer than 3 robust sigmas (at least
   0.15 mm) and their normals agree within 45°; gum, the CT's other jaw and streaks find no
   partner that close and drop out. Nearest neighbours from a scipy ``cKDTree``, the queries
   bounded at 2 mm (no pair farther is used).
3. **Inlier test.** Over all crown points: a point is an inlier when its plane distance is
   under 0.3 mm. Fewer than ``min_inliers`` (default 60 %) or an RMS over ``max_rms_mm`` (0.11 mm)
   raises :class:`~toothseg.errors.RegistrationError` (other jaw, other patient).

The crown points are the CT tooth vertices more than ``crown_offset_mm`` (1.5 mm) above
each tooth's crown-root junction along its axis: the part of the tooth an optical scanner
sees above the gum.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from toothseg.errors import RegistrationError

INLIER_MM = 0.3
MIN_INLIERS = 0.6
MAX_RMS_MM = 0.11  # same patient 0.07-0.08 mm on the phantoms, another patient 0.14
#: voxel size of the coarse scan copy the global starts are tried on
COARSE_MM = 1.0


@dataclass
class Registration:
    """A similarity CT world RAS mm -> optical frame.

    Attributes
    ----------
    matrix : (4, 4) float64, row-major, x_opt = matrix @ [x_ct, 1]
    scale : float
    rms_mm : float, RMS plane distance of the inlier crown points (optical mm)
    inlier_fraction : float, crown points within 0.3 mm of the scan
    method : str
    hypotheses : int, global starts tried
    """

    matrix: np.ndarray
    scale: float
    rms_mm: float
    inlier_fraction: float
    method: str
    hypotheses: int = 0
    detail: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "matrix": np.round(self.matrix, 8).tolist(),
            "scale": round(self.scale, 6),
            "rms_mm": round(self.rms_mm, 4),
            "inlier_fraction": round(self.inlier_fraction, 4),
            "method": self.method,
        }


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> np.ndarray:
    """(4, 4) least-squares similarity mapping src (n, 3) onto dst (n, 3) (Umeyama 1991);
    a rigid motion when ``with_scale`` is False.
    """
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    if len(src) < 3:
        raise RegistrationError("a similarity needs at least 3 point pairs")
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    cov = b.T @ a / len(src)
    u, d, vt = np.linalg.svd(cov)
    e = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        e[2] = -1.0
    r = u @ np.diag(e) @ vt
    var = (a**2).sum() / len(src)
    s = float((d * e).sum() / var) if var > 0 and with_scale else 1.0
    m = np.eye(4)
    m[:3, :3] = s * r
    m[:3, 3] = md - s * r @ ms
    return m


def voxel_subsample(p: np.ndarray, n: np.ndarray, voxel_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """One point per occupied ``voxel_mm`` cube: the mean of its points and their mean normal.

    Parameters
    ----------
    p, n : (m, 3) float64 points and unit normals.
    voxel_mm : edge of the cubes (mm).

    Returns
    -------
    (k, 3) points and (k, 3) unit normals, k <= m.
    """
    c = np.floor((p - p.min(0)) / voxel_mm).astype(np.int64)
    dims = c.max(0) + 1
    _, inv = np.unique((c[:, 0] * dims[1] + c[:, 1]) * dims[2] + c[:, 2], return_inverse=True)
    inv = inv.ravel()
    cnt = np.bincount(inv).astype(np.float64)
    q = np.stack([np.bincount(inv, p[:, i]) for i in range(3)], 1) / cnt[:, None]
    qn = np.stack([np.bincount(inv, n[:, i]) for i in range(3)], 1)
    ln = np.linalg.norm(qn, axis=1, keepdims=True)
    return q, qn / np.where(ln > 0, ln, 1.0)


def _apply(m: np.ndarray, p: np.ndarray) -> np.ndarray:
    result: np.ndarray = p @ m[:3, :3].T + m[:3, 3]
    return result


def _rodrigues(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    result: np.ndarray = np.eye(3) + np.sin(th) * kx + (1 - np.cos(th)) * kx @ kx
    return result


def _pca(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c = p.mean(0)
    w, v = np.linalg.eigh(np.cov((p - c).T))
    return c, v[:, ::-1]  # columns by decreasing variance


def _icp_point(
    src: np.ndarray,
    tree: cKDTree,
    tgt: np.ndarray,
    m: np.ndarray,
    iters: int,
    keep: float = 0.7,
    tol_mm: float = 1e-3,
    with_scale: bool = True,
) -> np.ndarray:
    x_prev = None
    for _ in range(iters):
        x = _apply(m, src)
        if x_prev is not None and np.abs(x - x_prev).max() < tol_mm:
            break  # converged: no point moved by more than tol_mm
        x_prev = x
        d, j = tree.query(x, workers=1)
        sel = d <= np.quantile(d, keep)
        m = umeyama(src[sel], tgt[j[sel]], with_scale)
    return m


def _icp_plane(
    src: np.ndarray,
    src_n: np.ndarray,
    tree: cKDTree,
    tgt: np.ndarray,
    tgt_n: np.ndarray,
    m: np.ndarray,
    iters: int,
    rng: np.random.Generator,
    n_sample: int,
    with_scale: bool = True,
) -> np.ndarray:
    sigma = 1.0
    for it in range(iters):
        idx = rng.choice(len(src), min(n_sample, len(src)), replace=False)
        x = _apply(m, src[idx])
        xn = src_n[idx] @ m[:3, :3].T
        xn /= np.linalg.norm(xn, axis=1, keepdims=True)
        # pairs farther than 2 mm are never used; the bound also keeps far queries cheap
        dist, j = tree.query(x, workers=1, distance_upper_bound=2.0)
        j = np.minimum(j, len(tgt) - 1)
        q, qn = tgt[j], tgt_n[j]
        r = np.einsum("ij,ij->i", x - q, qn)
        ok = (
            (np.abs(r) < max(3.0 * sigma, 0.15))
            & (np.einsum("ij,ij->i", xn, qn) > 0.7)
            & (dist < 2.0)
        )
        if ok.sum() < 20:
            break
        sigma = 1.4826 * float(np.median(np.abs(r[ok])))
        c = x[ok].mean(0)
        a = x[ok] - c
        jac = np.concatenate(
            [np.cross(a, qn[ok]), np.einsum("ij,ij->i", a, qn[ok])[:, None], qn[ok]], 1
        )
        if not with_scale:  # rigid: no scale column
            jac = jac[:, [0, 1, 2, 4, 5, 6]]
        # normal equations (7 x 7): lstsq on the (n, 7) Jacobian costs 15 ms at n = 6000
        sol, *_ = np.linalg.lstsq(jac.T @ jac, jac.T @ -r[ok], rcond=None)
        if not with_scale:
            sol = np.r_[sol[:3], 0.0, sol[3:]]
        w, ds, t = sol[:3], sol[3], sol[4:]
        up = np.eye(4)
        up[:3, :3] = (1.0 + ds) * _rodrigues(w)
        up[:3, 3] = c + t - up[:3, :3] @ c
        m = up @ m
        if np.linalg.norm(w) < 1e-6 and abs(ds) < 1e-6 and np.linalg.norm(t) < 1e-5 and it > 5:
            break
    return m


def score(
    m: np.ndarray,
    src: np.ndarray,
    src_n: np.ndarray,
    tree: cKDTree,
    tgt: np.ndarray,
    tgt_n: np.ndarray,
) -> tuple[float, float]:
    """(inlier fraction, RMS mm of inliers) of crown points src (n, 3) under m."""
    x = _apply(m, src)
    xn = src_n @ m[:3, :3].T
    xn /= np.linalg.norm(xn, axis=1, keepdims=True)
    dist, j = tree.query(x, workers=1, distance_upper_bound=2 * INLIER_MM)
    j = np.minimum(j, len(tgt) - 1)
    r = np.einsum("ij,ij->i", x - tgt[j], tgt_n[j])
    inl = (
        (np.abs(r) < INLIER_MM)
        & (dist < 2 * INLIER_MM)
        & (np.einsum("ij,ij->i", xn, tgt_n[j]) > 0.5)
    )
    frac = float(inl.mean()) if len(inl) else 0.0
    rms = float(np.sqrt(np.mean(r[inl] ** 2))) if inl.any() else float("inf")
    return frac, rms


def register(
    src: np.ndarray,
    src_n: np.ndarray,
    tgt: np.ndarray,
    tgt_n: np.ndarray,
    landmarks: tuple[np.ndarray, np.ndarray] | None = None,
    seed: int = 0,
    min_inliers: float = MIN_INLIERS,
    max_rms_mm: float = MAX_RMS_MM,
    check: bool = True,
    coarse_mm: float = COARSE_MM,
    n_start: int = 600,
    refine: int = 6,
    max_starts: int = 12,
    tilts_deg: tuple[float, ...] = (),
) -> Registration:
    """Register CT crown points to an optical scan.

    Parameters
    ----------
    src, src_n : (n, 3) float64 CT crown points (world RAS mm) and their outward unit normals.
    tgt, tgt_n : (m, 3) float64 optical scan vertices and outward unit normals.
    landmarks : optional ((k, 3) CT points, (k, 3) optical points), k >= 3.
    seed : random subsampling seed.
    min_inliers, max_rms_mm : the inlier test; ``check=False`` returns a failing fit too.
    coarse_mm : voxel size (mm) of the coarse copy of the scan on which every start is tried.
    n_start : crown points each start is tried with on the coarse scan.
    refine : how many of the best starts are refined on the full scan at a time.
    max_starts : how far down the ranking of starts to go while no fit passes the test.
    tilts_deg : the PCA hypotheses are also tilted by these angles (each sign) about the
        source's first and second axes (5 times the starts for one angle): a scan's gum and
        palate can tilt its least axis away from the crowns' (by 14° on a real-anatomy pair).

    Returns
    -------
    Registration

    Raises
    ------
    RegistrationError
        Too few points, or the best fit fails the inlier test.
    """
    src = np.asarray(src, np.float64)
    tgt = np.asarray(tgt, np.float64)
    if len(src) < 50 or len(tgt) < 50:
        raise RegistrationError(
            f"too few points to register ({len(src)} CT crown points, {len(tgt)} optical vertices)"
        )
    rng = np.random.default_rng(seed)
    tree = cKDTree(tgt)
    ci = rng.choice(len(src), min(1200, len(src)), replace=False)
    coarse, coarse_n = src[ci], src_n[ci]
    starts: list[np.ndarray] = []
    if landmarks is not None:
        a, b = (np.asarray(x, np.float64).reshape(-1, 3) for x in landmarks)
        if len(a) != len(b) or len(a) < 3:
            raise RegistrationError("landmarks need at least 3 pairs of CT and optical points")
        starts.append(umeyama(a, b))
        method = "landmarks + trimmed point-to-plane ICP (7 DOF)"
    else:
        cs, es = _pca(src)
        ct_, et = _pca(tgt)
        tilts = [np.eye(3)]
        for t in tilts_deg:
            if t:
                tilts += [
                    _rodrigues(np.deg2rad(t) * sg * ax) for ax in np.eye(3)[:2] for sg in (1, -1)
                ]
        for flip in (1.0, -1.0):
            for k in range(12):
                ang = np.deg2rad(30.0 * k)
                # rotate the source frame about its third axis, flip the third axis with the first
                d = np.diag([flip, 1.0, flip])
                rz = np.array(
                    [[np.cos(ang), -np.sin(ang), 0], [np.sin(ang), np.cos(ang), 0], [0, 0, 1]]
                )
                for tilt in tilts:
                    r = et @ rz @ d @ tilt @ es.T
                    m = np.eye(4)
                    m[:3, :3] = r
                    m[:3, 3] = ct_ - r @ cs
                    starts.append(m)
        method = "PCA arch hypotheses + trimmed point-to-plane ICP (7 DOF)"
    # every start on a coarse copy of the scan (one point per coarse_mm voxel): far from the
    # scan, a nearest-neighbour query in the full tree visits most of it
    cv, cn = voxel_subsample(tgt, tgt_n, coarse_mm)
    ctree = cKDTree(cv)
    ranked: list[tuple[tuple[float, float], np.ndarray]] = []
    few, few_n = coarse[:n_start], coarse_n[:n_start]  # coarse is a random sample already
    for m0 in starts:
        # rigid on the coarse copy (the scale is a few per cent: left to the refinement, it
        # cannot shrink or grow a wrong start into a fit)
        m = _icp_point(few, ctree, cv, m0, 15, with_scale=landmarks is not None)
        s = float(np.cbrt(np.linalg.det(m[:3, :3])))
        if not 0.7 < s < 1.4:
            continue
        m = _icp_plane(
            few, few_n, ctree, cv, cn, m, 10, rng, len(few), with_scale=landmarks is not None
        )
        x = _apply(m, few)
        xn = few_n @ m[:3, :3].T
        d, j = ctree.query(x, workers=1)
        r = np.abs(np.einsum("ij,ij->i", x - cv[j], cn[j]))
        near = (r < 0.5) & (d < 2.0 * coarse_mm) & (np.einsum("ij,ij->i", xn, cn[j]) > 0.0)
        ranked.append(((float(near.mean()), -float(np.median(r))), m))
    if not ranked:
        raise RegistrationError("registration found no plausible start (scale out of range)")
    ranked.sort(key=lambda x: x[0], reverse=True)
    # the best few on the full scan: a short point-to-plane ICP each, the two with the most
    # points within 0.5 mm get the full refinement and the inlier test decides; when neither
    # passes, the next few starts of the ranking are tried (up to ``max_starts``)
    best: tuple[float, float, np.ndarray] | None = None
    for b0 in range(0, min(len(ranked), max_starts), refine):
        short = []
        for _, m in ranked[b0 : b0 + refine]:
            m = _icp_plane(coarse, coarse_n, tree, tgt, tgt_n, m, 10, rng, len(coarse))
            d, _ = tree.query(_apply(m, coarse), workers=1, distance_upper_bound=5.0)
            short.append(((float((d < 0.5).mean()), -float(np.median(d))), m))
        short.sort(key=lambda x: x[0], reverse=True)
        for _, m in short[:2]:
            m = _icp_plane(src, src_n, tree, tgt, tgt_n, m, 40, rng, 6000)
            frac, rms = score(m, src, src_n, tree, tgt, tgt_n)
            if best is None or frac > best[0]:
                best = (frac, rms, m)
            if frac >= min_inliers and rms <= max_rms_mm:
                break
        if best is not None and best[0] >= min_inliers and best[1] <= max_rms_mm:
            break
    assert best is not None
    frac, rms, m = best
    scale = float(np.cbrt(np.linalg.det(m[:3, :3])))
    reg = Registration(m, scale, rms, frac, method, len(starts))
    if check and (frac < min_inliers or rms > max_rms_mm):
        raise RegistrationError(
            f"the CT teeth do not match the optical scan: {100 * frac:.0f} % of the crown points "
            f"within {INLIER_MM} mm (need {100 * min_inliers:.0f} %), RMS {rms:.3f} mm "
            f"(limit {max_rms_mm} mm); another patient, the other jaw or a scan without these teeth"
        )
    return reg
