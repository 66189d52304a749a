"""CT + intraoral-scan phantom pairs that know their own truth (issue 14 test data).

:func:`make_pair` builds a CBCT phantom with :func:`toothseg.ct.phantom.make_phantom` and,
from the same analytic teeth, the optical scan a dentist would take of one jaw: the crowns
above the gum line and the gum around them, as an open triangle mesh.

* Surface: the zero level of ``min(tooth SDF, gum SDF)`` sampled on its own grid (default
  0.15 mm, finer than the CT and not aligned with it) and triangulated by marching cubes;
  the gum is a band of half width ``b + 1.5 mm`` around each tooth line whose top lies
  ``gum_margin_mm`` above the cemento-enamel junction.
* Borders: the scan ends ``border_mm`` below the gum top along a ragged line (the depth
  varies by +-1 mm around the arch, in 3-7 mm waves plus per-face jitter).
* Holes: ``holes`` discs of 0.4-1.2 mm radius removed at random places.
* Noise: Gaussian displacement of every vertex along its normal, ``noise_mm`` (20 µm).
* Pose: a random similarity x_opt = s R x_ct + t, uniform rotation, ``|t_i| <= 50 mm``
  about the arch centre, ``s`` within ``1 +- scale_range``.

Truth: ``matrix`` (4x4, CT world RAS mm -> optical), the per-vertex tooth number of the scan
(0 gum), the noise-free vertices, the CT phantom's per-voxel labels and per-tooth axes.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from toothseg.ct.phantom import Phantom, _build_teeth, _Tooth, _tooth_fields, make_phantom, rotation
from toothseg.geometry.topology import vertex_normals


@dataclass
class PhantomPair:
    """A CT phantom and an optical scan of one of its jaws.

    Attributes
    ----------
    ct : Phantom
    vertices : (n, 3) float64, the optical scan in its own frame (mm), with noise
    faces : (m, 3) int64
    vertex_fdi : (n,) int16, FDI of the tooth under each vertex, 0 on the gum
    clean_vertices : (n, 3) float64, the same vertices before noise
    matrix : (4, 4) float64, CT world RAS mm -> optical frame (similarity)
    scale : float, the uniform scale of ``matrix``
    jaw : ``"upper"`` or ``"lower"``
    """

    ct: Phantom
    vertices: np.ndarray
    faces: np.ndarray
    vertex_fdi: np.ndarray
    clean_vertices: np.ndarray
    matrix: np.ndarray
    scale: float
    jaw: str


def random_similarity(
    rng: np.random.Generator,
    center: np.ndarray,
    max_shift_mm: float = 50.0,
    scale_range: float = 0.05,
) -> np.ndarray:
    """(4, 4) x -> s R (x - center) + center + t, R uniform, t uniform in +-max_shift_mm."""
    from scipy.spatial.transform import Rotation

    r = Rotation.random(random_state=rng).as_matrix()
    s = 1.0 + rng.uniform(-scale_range, scale_range)
    t = rng.uniform(-max_shift_mm, max_shift_mm, 3)
    m = np.eye(4)
    m[:3, :3] = s * r
    m[:3, 3] = center + t - s * r @ center
    return m


def _gum_sdf(q: np.ndarray, teeth: Sequence[_Tooth], sign: float, margin: float) -> np.ndarray:
    """Approximate SDF (mm, < 0 inside) of the gum band at anatomy points q (n, 3)."""
    best = np.full(len(q), np.inf)
    top = np.zeros(len(q))
    for t in teeth:
        u = t.frame[:2, 0] / np.linalg.norm(t.frame[:2, 0])
        rel = q[:, :2] - t.origin[:2]
        along = np.clip(rel @ u, -t.a, t.a)
        d = np.linalg.norm(rel - along[:, None] * u, axis=1) - (t.b + 1.5)
        take = d < best
        best[take] = d[take]
        top[take] = sign * t.origin[2] + margin
    h = sign * q[:, 2] - top
    result: np.ndarray = np.maximum(best, h)
    return result


def optical_surface(
    teeth: Sequence[_Tooth],
    jaw: str,
    res_mm: float = 0.15,
    gum_margin_mm: float = 1.0,
    depth_mm: float = 9.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed zero level of ``min(teeth, gum)`` around the crowns of ``teeth`` (anatomy mm).

    Returns vertices (n, 3) float64, faces (m, 3) int64 (outward) and the per-vertex
    FDI (n,) int16 (0 gum), before any border, hole or noise is applied.
    """
    from skimage.measure import marching_cubes

    sign = -1.0 if jaw == "upper" else 1.0  # occlusal height = sign * z
    corners = np.concatenate(
        [
            t.origin[None]
            + np.array(
                [
                    [sx * (t.a + 3.0), sy * (t.b + 3.0), sz]
                    for sx in (-1, 1)
                    for sy in (-1, 1)
                    for sz in (-depth_mm, t.hc + 1.0)
                ]
            )
            @ t.frame.T
            for t in teeth
        ]
    )
    lo, hi = corners.min(0) - 1.0, corners.max(0) + 1.0
    # a grid not aligned with the CT's: shifted by a third of a cell
    axes = [np.arange(a + res_mm / 3.0, b, res_mm) for a, b in zip(lo, hi, strict=True)]
    shape = tuple(len(a) for a in axes)
    f = np.full(shape, np.inf, np.float32)
    for t in teeth:
        box = (
            t.origin[None]
            + np.array(
                [
                    [sx * (t.a + 1.0), sy * (t.b + 1.0), sz]
                    for sx in (-1, 1)
                    for sy in (-1, 1)
                    for sz in (-20.0, t.hc + 1.0)
                ]
            )
            @ t.frame.T
        )
        i0 = [max(int(np.searchsorted(a, m)) - 1, 0) for a, m in zip(axes, box.min(0), strict=True)]
        i1 = [int(np.searchsorted(a, m)) + 1 for a, m in zip(axes, box.max(0), strict=True)]
        sl = tuple(slice(a, b) for a, b in zip(i0, i1, strict=True))
        g = np.stack(
            np.meshgrid(*[ax[s] for ax, s in zip(axes, sl, strict=True)], indexing="ij"), -1
        )
        d, _ = _tooth_fields(g.reshape(-1, 3), t)
        f[sl] = np.minimum(f[sl], d.reshape(g.shape[:3]))
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    dg = _gum_sdf(g, teeth, sign, gum_margin_mm).reshape(shape).astype(np.float32)
    field = np.minimum(np.minimum(f, 5.0), dg)
    # cap the gum far below the scan's border so the level set closes
    hz = sign * g[:, 2].reshape(shape)
    floor = min(sign * t.origin[2] for t in teeth) - depth_mm
    field = np.maximum(field, (floor - hz).astype(np.float32))
    field = np.pad(field, 1, constant_values=5.0)
    v, fc, _, _ = marching_cubes(field, 0.0, spacing=(res_mm,) * 3, allow_degenerate=False)
    v = v.astype(np.float64) + (np.array([a[0] for a in axes]) - res_mm)
    fc = fc.astype(np.int64)  # skimage winds counter-clockwise seen from the high (outside) values
    # per-vertex truth: the tooth whose field is lowest, unless the gum is lower
    dt = np.full(len(v), np.inf)
    lab = np.zeros(len(v), np.int16)
    for t in teeth:
        d, _ = _tooth_fields(v, t)
        take = d < dt
        dt[take] = d[take]
        lab[take] = t.fdi
    dgv = _gum_sdf(v, teeth, sign, gum_margin_mm)
    lab[dgv < dt - 1e-3] = 0
    return v, fc, lab


def _compact(
    v: np.ndarray, f: np.ndarray, keep: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    f = f[keep]
    used = np.unique(f)
    remap = np.full(len(v), -1, np.int64)
    remap[used] = np.arange(len(used))
    return v[used], remap[f], used


def finish_scan(
    v: np.ndarray,
    f: np.ndarray,
    lab: np.ndarray,
    jaw: str,
    gum_top: float,
    rng: np.random.Generator,
    pose_r: np.ndarray,
    posed: bool,
    border_mm: float,
    holes: int,
    noise_mm: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """A closed surface in anatomy mm made a scanner's mesh (shared by the phantom pairs).

    The border is cut ``border_mm`` below ``gum_top`` (occlusal height, mm) along a ragged
    line, ``holes`` discs are punched, the largest piece is kept, the anatomy is turned by
    ``pose_r`` into the CT's world and, when ``posed``, by a random similarity, and normal
    noise of ``noise_mm`` is added (faces it makes cross are dropped).

    Returns
    -------
    noisy : (n, 3) float64, f : (m, 3) int64, lab : (n,) per-vertex truth,
    clean : (n, 3) float64 (before the noise), matrix : (4, 4), scale : float
    """
    sign = -1.0 if jaw == "upper" else 1.0
    # ragged border: drop faces below the gum top - border_mm +- 1 mm waves and jitter
    ang = np.arctan2(v[:, 1] - v[:, 1].mean(), v[:, 0] - v[:, 0].mean())
    waves = sum(
        rng.uniform(0.2, 0.5) * np.sin(k * ang + rng.uniform(0, 2 * np.pi)) for k in (7, 13, 23)
    )
    cut = gum_top - border_mm + waves + rng.normal(0.0, 0.15, len(v))
    vkeep = sign * v[:, 2] > cut
    fkeep = vkeep[f].all(1)
    # holes: discs around random surface points
    if holes:
        centers = v[rng.choice(np.flatnonzero(vkeep), holes, replace=False)]
        radii = rng.uniform(0.4, 1.2, holes)
        cen = v[f].mean(1)
        d = np.linalg.norm(cen[:, None, :] - centers[None], axis=2)
        fkeep &= ~(d < radii[None]).any(1)
    v, f, used = _compact(v, f, fkeep)
    lab = lab[used]
    # the scan is one piece: keep the largest connected component
    import trimesh

    comp = trimesh.graph.connected_component_labels(
        trimesh.Trimesh(v, f, process=False).face_adjacency, node_count=len(f)
    )
    big = comp == np.bincount(comp).argmax()
    v, f, used = _compact(v, f, big)
    lab = lab[used]
    n = vertex_normals(v, f)
    # anatomy -> CT world (the phantom's head pose), then the random similarity
    clean_world = v @ pose_r.T
    if not posed:
        m = np.eye(4)
    else:
        center = clean_world.mean(0)
        m = random_similarity(rng, center)
    scale = float(np.cbrt(np.linalg.det(m[:3, :3])))
    clean = clean_world @ m[:3, :3].T + m[:3, 3]
    nrm = (n @ pose_r.T) @ (m[:3, :3].T / scale)
    # scanner noise along the normal: white noise averaged over each vertex's ring twice (a
    # scanner's fused range images are locally correlated), rescaled to ``noise_mm``
    from toothseg.ct.surface import umbrella_matrix

    u = umbrella_matrix(len(v), f)
    z = rng.normal(0.0, 1.0, len(v))
    z = u @ (u @ z)
    z *= noise_mm / max(float(z.std()), 1e-12)
    noisy = clean + nrm * z[:, None]
    # marching cubes leaves slivers that the noise can fold through a neighbour; a scanner's
    # mesh has none: drop the faces that cross (they become tiny holes)
    from toothseg.ct.surface import self_intersections

    for _ in range(3):
        bad = np.asarray(self_intersections(noisy, f, return_pairs=True))
        if len(bad) == 0:
            break
        keep = np.ones(len(f), bool)
        keep[bad.ravel()] = False
        noisy, f, used = _compact(noisy, f, keep)
        clean, lab = clean[used], lab[used]
    return noisy, f, lab, clean, m, scale


def make_pair(
    jaw: str = "upper",
    ct_jaws: Sequence[str] | None = None,
    quadrants: Iterable[int] = (1, 2, 3, 4),
    missing: Iterable[int] = (),
    spacing: Sequence[float] = (0.4, 0.4, 0.4),
    seed: int = 0,
    pose_seed: int | None = 0,
    optical_res_mm: float = 0.15,
    noise_mm: float = 0.02,
    holes: int = 8,
    border_mm: float = 5.0,
    gum_margin_mm: float = 1.0,
    **ct_kwargs: Any,
) -> PhantomPair:
    """A CT phantom and an optical scan of its ``jaw`` in a random similarity pose.

    Parameters
    ----------
    jaw : the scanned jaw, ``"upper"`` or ``"lower"``.
    ct_jaws : the jaws in the CT (default both).
    quadrants, missing, spacing, seed, ct_kwargs : passed to :func:`make_phantom`.
    pose_seed : seed of the random pose; None keeps the CT frame (identity).
    optical_res_mm : grid step of the scan's marching cubes (its edge length).
    noise_mm : standard deviation of the scanner noise along the normal.
    holes : number of holes punched into the scan.
    border_mm : how far below the gum top the scan ends (a ragged line).

    Returns
    -------
    PhantomPair
    """
    if jaw not in ("upper", "lower"):
        raise ValueError(f"jaw must be 'upper' or 'lower', not {jaw!r}")
    ct_jaws = tuple(ct_jaws or ("upper", "lower"))
    quadrants = tuple(quadrants)
    missing = tuple(missing)
    ct = make_phantom(
        spacing=spacing, jaws=ct_jaws, quadrants=quadrants, missing=missing, seed=seed, **ct_kwargs
    )
    # the same analytic teeth as make_phantom: its generator draws them first from its seed
    qs = set(quadrants)
    jaws_eff = [j for j in ct_jaws if any(q in qs for q in ((1, 2) if j == "upper" else (3, 4)))]
    teeth = [
        t
        for t in _build_teeth(
            jaws_eff,
            missing,
            np.random.default_rng(seed),
            ct_kwargs.get("occlusion_gap", -0.4),
            ct_kwargs.get("fillings", ()),
            0.05,
            ct_kwargs.get("contact_mm", 0.24),
        )
        if t.fdi // 10 in qs and (t.fdi // 10 in (1, 2)) == (jaw == "upper")
    ]
    if not teeth:
        raise ValueError(f"no {jaw} teeth in quadrants {quadrants}")
    rng = np.random.default_rng(None if pose_seed is None else 10_000 + pose_seed)
    v, f, lab = optical_surface(teeth, jaw, optical_res_mm, gum_margin_mm)
    sign = -1.0 if jaw == "upper" else 1.0
    tops = np.array([sign * t.origin[2] + gum_margin_mm for t in teeth])
    pose_r = rotation(*ct_kwargs.get("pose", (0.0, 0.0, 0.0)))
    noisy, f, lab, clean, m, scale = finish_scan(
        v,
        f,
        lab,
        jaw,
        float(tops.min()),
        rng,
        pose_r,
        pose_seed is not None,
        border_mm,
        holes,
        noise_mm,
    )
    return PhantomPair(ct, noisy, f, lab, clean, m, scale, jaw)


def apply(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(n, 3) points through a (4, 4) affine matrix."""
    result: np.ndarray = np.asarray(points, np.float64) @ matrix[:3, :3].T + matrix[:3, 3]
    return result
