"""CBCT phantoms that know their own truth.

:func:`make_phantom` builds both dental arches (or one) from analytic teeth: a crown
(superellipsoid) with an enamel cap brighter than dentin, a pulp chamber and canals, one to
three tapered roots by tooth type, set in alveolar bone (cancellous inside, cortical plates
and lamina dura) behind a 0.1-0.3 mm periodontal gap, in soft tissue. Neighbouring crowns
overlap slightly, so they touch with no gap at all; with ``occlusion=True`` the upper and
lower cusps touch too (mouth closed). The image is degraded by partial volume (2x2x2
supersampling), a Gaussian point-spread function, noise, anisotropic voxels, an oblique
voxel grid, a head pose and metal fillings with streak artefacts.

:func:`toothseg.ct.label_phantom.phantom_from_label_map` turns a real label map (tooth /
bone / canal classes, no intensities) into a CT-like volume with the same degradations.

The truth per tooth is the label at each voxel centre; root length is measured from the
cemento-enamel junction (where the enamel cap ends) to the apex along the tooth's axis.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage as ndi

from toothseg.io.volume import Volume

# per position 1..8: mesiodistal width, buccolingual depth, crown height, root length (mm),
# and roots as (mesiodistal offset, buccolingual offset, relative length) in crown radii
_ROOTS_1 = ((0.0, 0.0, 1.0),)
_ROOTS_2BL = ((0.0, 0.45, 0.92), (0.0, -0.45, 1.0))
_ROOTS_2MD = ((0.45, 0.0, 1.0), (-0.45, 0.0, 0.9))
_ROOTS_3 = ((0.4, 0.4, 0.9), (-0.4, 0.4, 0.88), (0.0, -0.45, 1.0))
UPPER_TYPES = {
    1: (8.5, 7.0, 10.0, 13.0, _ROOTS_1),
    2: (6.5, 6.0, 9.0, 13.0, _ROOTS_1),
    3: (7.5, 8.0, 10.0, 16.5, _ROOTS_1),
    4: (7.0, 9.0, 8.5, 14.0, _ROOTS_2BL),
    5: (6.5, 9.0, 8.0, 14.0, _ROOTS_1),
    6: (10.0, 11.0, 7.5, 13.0, _ROOTS_3),
    7: (9.0, 11.0, 7.0, 12.5, _ROOTS_3),
    8: (8.5, 10.0, 6.5, 11.0, _ROOTS_3),
}
LOWER_TYPES = {
    1: (5.2, 6.0, 9.0, 12.5, _ROOTS_1),
    2: (5.8, 6.3, 9.5, 14.0, _ROOTS_1),
    3: (7.0, 7.5, 11.0, 16.0, _ROOTS_1),
    4: (7.0, 7.5, 8.5, 14.0, _ROOTS_1),
    5: (7.0, 8.0, 8.0, 14.5, _ROOTS_1),
    6: (11.0, 10.5, 7.5, 14.0, _ROOTS_2MD),
    7: (10.5, 10.0, 7.0, 13.0, _ROOTS_2MD),
    8: (10.0, 9.5, 7.0, 11.5, _ROOTS_2MD),
}
ALL_FDI = tuple(q * 10 + t for q in (1, 2, 3, 4) for t in range(1, 9))
APEX_RADIUS = 0.6


@dataclass
class ToothTruth:
    """Analytic truth of one phantom tooth (world RAS mm)."""

    fdi: int
    apex: np.ndarray  # (3,) deepest root tip
    cej: np.ndarray  # (3,) axis point at the cemento-enamel junction
    axis: np.ndarray  # (3,) unit, from apex towards the crown
    root_length_mm: float  # CEJ to apex along the axis
    crown_height_mm: float  # CEJ to the crown tip along the axis
    n_roots: int


@dataclass
class Phantom:
    """A phantom volume and its truth.

    Attributes
    ----------
    volume : Volume
        HU (int-valued float32) on the degraded grid.
    labels : (I, J, K) int16
        FDI of the tooth at each voxel centre, 0 elsewhere.
    teeth : dict[int, ToothTruth]
    fillings : list of (3,) float64 world positions of metal fillings
    """

    volume: Volume
    labels: np.ndarray
    teeth: dict[int, ToothTruth]
    fillings: list[np.ndarray] = field(default_factory=list)


@dataclass
class _Tooth:
    fdi: int
    origin: np.ndarray  # CEJ centre, anatomy frame
    frame: np.ndarray  # (3,3) columns: mesiodistal u, buccolingual v, occlusal w
    a: float
    b: float
    hc: float
    roots: list[tuple[np.ndarray, np.ndarray, float]]  # (top (2,), apex (2,), length) in (u, v)
    filling: bool


def rotation(yaw: float = 0.0, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """(3, 3) rotation from angles in degrees about z (yaw), x (pitch), y (roll)."""
    y, p, r = np.deg2rad([yaw, pitch, roll])
    rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    ry = np.array([[np.cos(r), 0, np.sin(r)], [0, 1, 0], [-np.sin(r), 0, np.cos(r)]])
    result: np.ndarray = rz @ rx @ ry
    return result


def _arch_polyline(half_width: float, depth: float, n: int = 400) -> np.ndarray:
    """(n, 2) points of a parabolic arch y = depth * (1 - (x / half_width)^2), x from 0 to w."""
    x = np.linspace(0.0, half_width * 1.8, n)
    return np.stack([x, depth * (1.0 - (x / half_width) ** 2)], axis=1)


def _arch_point(poly: np.ndarray, s: float) -> tuple[np.ndarray, np.ndarray]:
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    x = np.interp(s, cum, poly[:, 0])
    y = np.interp(s, cum, poly[:, 1])
    i = int(np.clip(np.searchsorted(cum, s), 1, len(poly) - 1))
    t = poly[i] - poly[i - 1]
    return np.array([x, y]), t / np.linalg.norm(t)


def _build_teeth(
    jaws: Sequence[str],
    missing: Iterable[int],
    rng: np.random.Generator,
    occlusion_gap: float,
    fillings: Iterable[int],
    size_jitter: float,
    contact_mm: float = 0.24,
) -> list[_Tooth]:
    missing = set(missing)
    fill = set(fillings)
    teeth = []
    for jaw in jaws:
        types = UPPER_TYPES if jaw == "upper" else LOWER_TYPES
        scale = 1.0 + rng.uniform(-size_jitter, size_jitter)
        widths = {t: types[t][0] * scale for t in range(1, 9)}
        arch_len = sum(widths.values())
        # the arch grows with the teeth: half width ~ 0.62 of the arch length / 1.6
        hw = (26.0 if jaw == "upper" else 24.0) * arch_len / (sum(v[0] for v in types.values()))
        depth = (28.0 if jaw == "upper" else 25.0) * arch_len / (sum(v[0] for v in types.values()))
        poly = _arch_polyline(hw, depth)
        quadrants = (1, 2) if jaw == "upper" else (4, 3)
        for quad in quadrants:
            side = 1.0 if quad in (1, 4) else -1.0  # patient right is +x in RAS
            s = 0.0
            for t in range(1, 9):
                w_md, w_bl, hc, lr, roots = types[t]
                jit = 1.0 + rng.uniform(-size_jitter, size_jitter, 4)
                wmd = widths[t]
                s_c = s + wmd / 2.0
                s += wmd
                fdi = quad * 10 + t
                if fdi in missing:
                    continue
                p2, tan2 = _arch_point(poly, s_c)
                p2 = p2 * np.array([side, 1.0])
                tan2 = tan2 * np.array([side, 1.0])
                # 3-D frame: u mesiodistal (along the arch, away from the midline), v buccal, w
                # occlusal
                wdir = np.array([0.0, 0.0, -1.0 if jaw == "upper" else 1.0])
                tilt = rotation(*(rng.normal(0.0, 1.5, 3)))
                u = np.array([tan2[0], tan2[1], 0.0])
                v = np.cross(wdir, u)
                if np.dot(v[:2], p2) < 0:
                    v = -v
                frame = tilt @ np.stack([u, v, wdir], axis=1)
                a = wmd / 2.0 + contact_mm / 2.0  # neighbouring crowns overlap: they touch
                b = w_bl * jit[0] / 2.0
                hcj = hc * jit[1]
                tip_z = occlusion_gap / 2.0
                origin = np.array([p2[0], p2[1], 0.0]) - frame[:, 2] * (hcj + tip_z)
                rr = []
                lrj = lr * jit[2]
                for du, dv, rel in roots:
                    top = np.array([du * a, dv * b])
                    apex = top * (1.0 + rng.uniform(0.2, 0.6)) if (du or dv) else top.copy()
                    apex = apex + rng.normal(0.0, 0.4, 2)
                    rr.append((top, apex, lrj * rel))
                teeth.append(_Tooth(fdi, origin, frame, a, b, hcj, rr, fdi in fill))
    return teeth


def _tooth_fields(q: np.ndarray, th: _Tooth) -> tuple[np.ndarray, np.ndarray]:
    """Approximate signed distance (mm, < 0 inside) and HU class of one tooth at points q.

    q : (n, 3) anatomy coordinates. Returns d (n,) float32 and material (n,) uint8 with
    1 enamel, 2 dentin, 3 pulp, 4 metal.
    """
    loc = (q - th.origin) @ th.frame  # (u, v, w)
    u, v, w = loc[:, 0], loc[:, 1], loc[:, 2]
    # crown: superellipsoid from w = -1 (below the CEJ) to the tip at w = hc
    cz = (th.hc - 1.0) / 2.0
    cr = (th.hc + 1.0) / 2.0
    pw = 2.5
    f = (np.abs(u / th.a) ** pw + np.abs(v / th.b) ** pw) ** (2.0 / pw) + ((w - cz) / cr) ** 2
    rmin = min(th.a, th.b, cr)
    d_crown = (np.sqrt(f) - 1.0) * rmin
    d = d_crown
    d_pulp = (
        (
            np.sqrt(
                (u / (0.35 * th.a)) ** 2
                + (v / (0.35 * th.b)) ** 2
                + ((w - 0.3 * th.hc) / (0.3 * th.hc)) ** 2
            )
            - 1.0
        )
        * 0.35
        * rmin
    )
    for top, apex, length in th.roots:
        r_top = 0.55 * min(th.a, th.b) if len(th.roots) > 1 else 0.8 * min(th.a, th.b)
        w_top = 0.3 * th.hc
        w_tip = -length + APEX_RADIUS
        t = np.clip((w_top - w) / (w_top - w_tip), 0.0, 1.0)
        cu = top[0] + t * (apex[0] - top[0])
        cv = top[1] + t * (apex[1] - top[1])
        rad = r_top + t * (APEX_RADIUS - r_top)
        rho = np.sqrt((u - cu) ** 2 + (v - cv) ** 2)
        d_side = rho - rad
        below = w < w_tip
        d_tip = np.sqrt((u - apex[0]) ** 2 + (v - apex[1]) ** 2 + (w - w_tip) ** 2) - APEX_RADIUS
        d_root = np.where(below, d_tip, np.where(w > w_top, np.maximum(d_side, w - th.hc), d_side))
        d = np.minimum(d, d_root)
        # canal: a thin cone ending 1 mm short of the apex
        canal = np.maximum(rho - (0.2 * rad + 0.03), (w_tip + 1.0) - w)
        d_pulp = np.minimum(d_pulp, np.maximum(canal, w - 0.45 * th.hc))
    mat = np.full(d.shape, 2, np.uint8)
    thick = 0.5 + 0.8 * np.clip(w / (0.35 * th.hc), 0.0, 1.0)
    enamel = (d_crown > -thick) & (w > 0.0)
    mat[enamel] = 1
    mat[d_pulp < 0] = 3
    if th.filling:
        fm = (
            (u / (0.45 * th.a)) ** 2
            + (v / (0.4 * th.b)) ** 2
            + ((w - 0.85 * th.hc) / (0.2 * th.hc)) ** 2
        ) < 1.0
        mat[fm] = 4
    return d.astype(np.float32), mat


def _grid_affine(
    shape: Sequence[int], spacing: np.ndarray, center: np.ndarray, grid_rotation: np.ndarray
) -> np.ndarray:
    aff = np.eye(4)
    aff[:3, :3] = grid_rotation @ np.diag(spacing)
    aff[:3, 3] = center - aff[:3, :3] @ ((np.asarray(shape) - 1) / 2.0)
    return aff


def make_phantom(
    spacing: Sequence[float] = (0.4, 0.4, 0.4),
    jaws: Sequence[str] = ("upper", "lower"),
    missing: Iterable[int] = (),
    quadrants: Iterable[int] = (1, 2, 3, 4),
    pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
    grid_rotation: np.ndarray | None = None,
    shape: Sequence[int] | None = None,
    occlusion_gap: float = -0.4,
    pdl_gap: tuple[float, float] = (0.1, 0.3),
    noise_hu: float = 60.0,
    psf_mm: float = 0.25,
    fillings: Iterable[int] = (),
    streak_hu: float = 600.0,
    seed: int = 0,
    supersample: int = 2,
    hu: dict[str, float] | None = None,
    contact_mm: float = 0.24,
) -> Phantom:
    """Build a dental CBCT phantom with per-tooth truth.

    Parameters
    ----------
    spacing : (3,) voxel size in mm along i, j, k (anisotropic allowed, 0.2-0.5 mm typical).
    jaws : which arches to build, ``"upper"`` and/or ``"lower"``.
    missing : FDI numbers of absent teeth.
    quadrants : FDI quadrants to keep (others are left out, with their bone).
    pose : (yaw, pitch, roll) degrees of the head in the scanner.
    grid_rotation : (3, 3) rotation of the voxel axes in the world (oblique acquisition).
    shape : voxel counts; default: the bounding box of the anatomy plus 4 mm.
    occlusion_gap : mm between upper and lower cusp tips; negative = they overlap (closed).
    pdl_gap : range of the periodontal ligament width, drawn per tooth.
    noise_hu, psf_mm : Gaussian noise (HU) and point-spread sigma (mm).
    fillings : FDI numbers with a metal filling (streak artefacts of ``streak_hu``).
    seed : random seed (tooth sizes, tilts, root positions, noise).
    supersample : samples per voxel and axis for partial volume.
    hu : material HU overrides: enamel, dentin, pulp, metal, pdl, lamina, cortical,
        cancellous, soft, air.
    contact_mm : how far neighbouring crowns overlap along the arch (mm; > 0: they touch).

    Returns
    -------
    Phantom
    """
    rng = np.random.default_rng(seed)
    mats = {
        "enamel": 2900.0,
        "dentin": 1800.0,
        "pulp": 60.0,
        "metal": 5000.0,
        "pdl": 30.0,
        "lamina": 1150.0,
        "cortical": 1150.0,
        "cancellous": 650.0,
        "soft": 40.0,
        "air": -1000.0,
    }
    mats.update(hu or {})
    quadrants = set(quadrants)
    jaws = [j for j in jaws if any(q in quadrants for q in ((1, 2) if j == "upper" else (3, 4)))]
    teeth = [
        t
        for t in _build_teeth(jaws, missing, rng, occlusion_gap, fillings, 0.05, contact_mm)
        if t.fdi // 10 in quadrants
    ]
    pose_r = rotation(*pose)
    pose_t = np.array([0.0, 0.0, 0.0])
    # anatomy box
    pts = np.concatenate(
        [
            t.origin[None]
            + np.array(
                [
                    [sx * t.a, sy * t.b, sz]
                    for sx in (-1, 1)
                    for sy in (-1, 1)
                    for sz in (-18.0, t.hc)
                ]
            )
            @ t.frame.T
            for t in teeth
        ]
    )
    lo, hi = pts.min(0) - 4.0, pts.max(0) + 4.0
    center_anat = (lo + hi) / 2.0
    gr = np.eye(3) if grid_rotation is None else np.asarray(grid_rotation, np.float64)
    sp_mm = np.asarray(spacing, np.float64)
    if shape is None:
        ext = np.abs(np.linalg.inv(gr) @ pose_r) @ (hi - lo)
        shape = tuple(int(np.ceil(e / s)) + 1 for e, s in zip(ext, sp_mm, strict=True))
    shape = tuple(int(s) for s in shape)
    center_world = pose_r @ center_anat + pose_t
    aff = _grid_affine(shape, sp_mm, center_world, gr)
    # index -> anatomy coordinates: q = R^T (A ijk + t - pose_t)
    m_lin = pose_r.T @ aff[:3, :3]
    m_off = pose_r.T @ (aff[:3, 3] - pose_t)

    # 2-D rasters in the anatomy x-y plane: distance to each arch's tooth line, nearest tooth
    res2 = 0.2
    gx = np.arange(lo[0] - 10, hi[0] + 10, res2)
    gy = np.arange(lo[1] - 10, hi[1] + 10, res2)
    arch = {}
    for jaw in jaws:
        jt = [t for t in teeth if (t.fdi // 10 in (1, 2)) == (jaw == "upper")]
        img = np.zeros((gx.size, gy.size), np.int32)
        for idx, t in enumerate(jt):
            line = np.linspace(-t.a, t.a, 12)[:, None] * t.frame[:2, 0] + t.origin[:2]
            ii = np.clip(np.round((line[:, 0] - gx[0]) / res2).astype(int), 0, gx.size - 1)
            jj = np.clip(np.round((line[:, 1] - gy[0]) / res2).astype(int), 0, gy.size - 1)
            img[ii, jj] = idx + 1
        dist, (ni, nj) = ndi.distance_transform_edt(img == 0, sampling=res2, return_indices=True)
        nearest = img[ni, nj] - 1
        cej = np.array([t.origin[2] for t in jt])
        arch[jaw] = (
            dist.astype(np.float32),
            cej[nearest].astype(np.float32),
            np.array([t.b for t in jt])[nearest].astype(np.float32),
        )
    pdl = {t.fdi: rng.uniform(*pdl_gap) for t in teeth}

    labels = np.zeros(shape, np.int16)
    acc = np.zeros(shape, np.float32)
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    tooth_boxes = []
    inv = np.linalg.inv(m_lin)
    for t in teeth:
        corners = np.array(
            [
                t.origin + t.frame @ np.array([sx * (t.a + 1.5), sy * (t.b + 1.5), sz])
                for sx in (-1, 1)
                for sy in (-1, 1)
                for sz in (-19.0, t.hc + 1.5)
            ]
        )
        ijk = (corners - m_off) @ inv.T
        i0 = np.clip(np.floor(ijk.min(0)).astype(int), 0, np.array(shape) - 1)
        i1 = np.clip(np.ceil(ijk.max(0)).astype(int) + 1, 0, np.array(shape))
        tooth_boxes.append((i0, i1))
    # background (soft tissue, air, bone) at the voxel centres, slab by slab along k;
    # partial volume is sampled where it matters, at the teeth, their gap and lamina dura
    background = np.full(shape, mats["soft"], np.float32)
    bone_any = np.zeros(shape, bool)
    for k0 in range(0, shape[2], 32):
        k1 = min(k0 + 32, shape[2])
        g = np.stack(
            np.meshgrid(
                np.arange(shape[0], dtype=np.float32),
                np.arange(shape[1], dtype=np.float32),
                np.arange(k0, k1, dtype=np.float32),
                indexing="ij",
            ),
            -1,
        )
        q = g.reshape(-1, 3) @ m_lin.T + m_off
        bg = np.full(q.shape[0], mats["soft"], np.float32)
        head = (
            ((q[:, 0] - center_anat[0]) / (hi[0] - lo[0] + 20) * 2) ** 2
            + ((q[:, 1] - center_anat[1]) / (hi[1] - lo[1] + 24) * 2) ** 2
        ) < 1.0
        bg[~head] = mats["air"]
        coords = np.stack([(q[:, 0] - gx[0]) / res2, (q[:, 1] - gy[0]) / res2])
        bone_k = np.zeros(q.shape[0], bool)
        for jaw, (dist, cej, bl) in arch.items():
            dd = ndi.map_coordinates(dist, coords, order=1, mode="nearest")
            cc = ndi.map_coordinates(cej, coords, order=0, mode="nearest")
            hb = ndi.map_coordinates(bl, coords, order=0, mode="nearest") + 2.0
            h = q[:, 2] - (cc + 1.5) if jaw == "upper" else (cc - 1.5) - q[:, 2]
            inside = (dd < hb) & (h > 0) & (h < 24.0)
            edge = np.minimum(hb - dd, np.minimum(h, 24.0 - h))
            bone_k |= inside
            bg[inside] = np.where(edge[inside] < 1.0, mats["cortical"], mats["cancellous"])
        background[:, :, k0:k1] = bg.reshape(shape[0], shape[1], k1 - k0)
        bone_any[:, :, k0:k1] = bone_k.reshape(shape[0], shape[1], k1 - k0)

    best_center = np.full(shape, np.inf, np.float32)
    for ox in offsets:
        for oy in offsets:
            for oz in offsets:
                off = np.array([ox, oy, oz])
                center = bool(supersample % 2 == 1 and np.all(off == 0)) or (
                    supersample % 2 == 0
                    and ox == offsets[0]
                    and oy == offsets[0]
                    and oz == offsets[0]
                )
                tooth_d = np.full(shape, np.inf, np.float32)
                tooth_hu = np.zeros(shape, np.float32)
                tooth_gap = np.zeros(shape, np.float32)
                for t, (i0, i1) in zip(teeth, tooth_boxes, strict=True):
                    sl = tuple(slice(a, b) for a, b in zip(i0, i1, strict=True))
                    grid = np.stack(
                        np.meshgrid(
                            *[
                                np.arange(a, b, dtype=np.float32)
                                for a, b in zip(i0, i1, strict=True)
                            ],
                            indexing="ij",
                        ),
                        -1,
                    )
                    grid = grid.reshape(-1, 3) + off
                    if center:
                        grid_c = grid - off
                        dc, _ = _tooth_fields(grid_c @ m_lin.T + m_off, t)
                        dc = dc.reshape(grid.shape[0])
                        bc = best_center[sl].reshape(-1)
                        take = dc < np.minimum(bc, 0.0)
                        lab = labels[sl].reshape(-1)
                        lab[take] = t.fdi
                        bc[take] = dc[take]
                        labels[sl] = lab.reshape(labels[sl].shape)
                        best_center[sl] = bc.reshape(best_center[sl].shape)
                    d, mat = _tooth_fields(grid @ m_lin.T + m_off, t)
                    val = np.choose(
                        mat - 1, [mats["enamel"], mats["dentin"], mats["pulp"], mats["metal"]]
                    ).astype(np.float32)
                    td = tooth_d[sl].reshape(-1)
                    th_ = tooth_hu[sl].reshape(-1)
                    tg = tooth_gap[sl].reshape(-1)
                    better = d < td
                    td[better] = d[better]
                    th_[better] = val[better]
                    tg[better] = pdl[t.fdi]
                    tooth_d[sl] = td.reshape(tooth_d[sl].shape)
                    tooth_hu[sl] = th_.reshape(tooth_hu[sl].shape)
                    tooth_gap[sl] = tg.reshape(tooth_gap[sl].shape)
                sl_all = (slice(None), slice(None), slice(None))
                td = tooth_d[sl_all]
                socket = bone_any & (td < tooth_gap)
                lamina = bone_any & (td >= tooth_gap) & (td < tooth_gap + 0.35)
                val = np.where(socket, np.float32(mats["pdl"]), background)
                val[lamina] = mats["lamina"]
                acc += np.where(td < 0, tooth_hu, val)
    acc /= supersample**3
    if psf_mm > 0:
        acc = ndi.gaussian_filter(acc, psf_mm / sp_mm, truncate=3.0)
    fills = []
    if streak_hu > 0:
        for t in teeth:
            if not t.filling:
                continue
            c_anat = t.origin + t.frame[:, 2] * 0.85 * t.hc
            cw = pose_r @ c_anat + pose_t
            fills.append(cw)
            cijk = np.linalg.solve(aff[:3, :3], cw - aff[:3, 3])
            kk = np.arange(shape[2])
            near = np.abs((kk - cijk[2]) * sp_mm[2]) < 2.0
            if not near.any():
                continue
            ii, jj = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
            dx = (ii - cijk[0]) * sp_mm[0]
            dy = (jj - cijk[1]) * sp_mm[1]
            r = np.hypot(dx, dy)
            theta = np.arctan2(dy, dx)
            phase = rng.uniform(0, np.pi)
            c = np.cos(7.0 * theta + phase)
            streak = streak_hu * np.sign(c) * np.abs(c) ** 12 * np.exp(-r / 25.0) * (r > 1.5)
            wk = np.exp(-((((kk[near] - cijk[2]) * sp_mm[2]) / 1.2) ** 2))
            acc[:, :, near] += (streak[:, :, None] * wk[None, None, :]).astype(np.float32)
    if noise_hu > 0:
        acc += rng.normal(0.0, noise_hu, acc.shape).astype(np.float32)
    acc = np.round(acc)

    truths = {}
    for t in teeth:
        w_axis = pose_r @ t.frame[:, 2]
        apexes = [t.origin + t.frame @ np.array([ap[0], ap[1], -ln]) for _, ap, ln in t.roots]
        deep = int(np.argmax([ln for _, _, ln in t.roots]))
        apex = pose_r @ apexes[deep] + pose_t
        cej = pose_r @ t.origin + pose_t
        truths[t.fdi] = ToothTruth(
            t.fdi,
            apex,
            cej,
            w_axis,
            float(max(ln for _, _, ln in t.roots)),
            float(t.hc),
            len(t.roots),
        )
    return Phantom(Volume(acc, aff, "array"), labels, truths, fills)
