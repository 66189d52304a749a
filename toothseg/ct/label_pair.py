"""CT + intraoral-scan pairs built on a real CBCT label map (issue 14 test data).

The CT is :func:`toothseg.ct.label_phantom.phantom_from_label_map` (real tooth, root and
bone shapes, assigned intensities). The optical scan is the surface a scanner would see of
one jaw: the crowns of that jaw's teeth above a gum, with the border, holes, pose and noise
of :func:`toothseg.ct.optical_phantom.finish_scan`.

* Jaws: the map's own upper / lower tooth labels where it has them, else the teeth on either
  side of the occlusal level (the plane of least tooth area along the world S axis between
  the jaws, as the label phantom finds it).
* Crowns: the teeth within ``crown_mm`` of the local crown tip (the highest occlusal point
  of the jaw's teeth within 3 mm, smoothed along the arch). The CT's enamel is their outer
  1.2 mm (the label map has no enamel), so the CT shows a crown-root junction there.
* Gum: a sleeve ``gum_mm`` thick around the jaw's teeth, up to the crowns' lower end, so
  the crowns stand out of it as the scanner sees them.
* Surface: the zero level of ``min(tooth SDF, gum SDF)``, the SDFs from distance transforms
  in mm on the label map's grid, sampled trilinearly on the scan's own grid (``res_mm``,
  shifted a third of a cell against the CT's) and triangulated by marching cubes.

Truth: the transform (``matrix``), and per scan vertex 1 on a tooth, 0 on the gum. The label
maps do not tell the teeth apart, so there is no per-tooth truth.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage as ndi

from toothseg.ct.label_phantom import occlusal_level, phantom_from_label_map
from toothseg.ct.optical_phantom import PhantomPair, finish_scan
from toothseg.ct.phantom import Phantom


def _local_tip(
    mask: np.ndarray, z: np.ndarray, sign: float, s_ax: int, spacing: np.ndarray
) -> np.ndarray:
    """Occlusal height (mm) of the local crown tip over each column across the S axis: the
    highest point of ``mask`` within 3 mm, smoothed over 3 mm (2-D, the S axis removed).
    """
    occl = np.where(mask, sign * z, -np.inf)
    tip = occl.max(axis=s_ax)
    sp2 = np.delete(spacing, s_ax)
    r = np.maximum(1, np.round(3.0 / sp2).astype(int))
    tip = ndi.maximum_filter(tip, size=tuple(2 * r + 1))
    has = np.isfinite(tip)
    if not has.any():
        zero: np.ndarray = np.zeros(tip.shape)
        return zero
    if not has.all():  # columns without a tooth nearby: the nearest column's tip
        _, nearest = ndi.distance_transform_edt(~has, return_indices=True)
        tip = tip[tuple(nearest)]
    result: np.ndarray = ndi.gaussian_filter(tip, 3.0 / sp2)
    return result


def pair_from_label_map(
    labels: np.ndarray,
    affine: np.ndarray,
    classes: dict[int, str],
    jaw: str = "upper",
    seed: int = 0,
    pose_seed: int | None = 0,
    res_mm: float = 0.2,
    noise_mm: float = 0.02,
    holes: int = 8,
    border_mm: float = 5.0,
    gum_mm: float = 2.0,
    crown_mm: float = 6.5,
    jaw_labels: dict[int, str] | None = None,
) -> PhantomPair:
    """A CT phantom of a real label map and an optical scan of one of its jaws.

    Parameters
    ----------
    labels : (I, J, K) integer label map; affine : (4, 4) voxel -> RAS mm.
    classes : label value -> ``"tooth"``, ``"bone"``, ``"canal"`` (see
        :func:`~toothseg.ct.label_phantom.phantom_from_label_map`).
    jaw : ``"upper"`` or ``"lower"``, the scanned jaw.
    seed : noise seed of the CT; pose_seed : seed of the random similarity (None: identity).
    res_mm : the scan's grid step (its edge length), mm.
    noise_mm, holes, border_mm : scanner noise, holes and the border's depth below the gum,
        as in :func:`~toothseg.ct.optical_phantom.make_pair`.
    gum_mm : thickness of the gum around the teeth, mm.
    crown_mm : the crowns' height below the local crown tip (where enamel and gum end), mm.
    jaw_labels : label value -> ``"upper"`` / ``"lower"`` where the map tells the jaws'
        teeth apart; otherwise they are split at the occlusal level.

    Returns
    -------
    PhantomPair
        ``ct.labels`` is 1 on the scanned jaw's tooth voxels and 2 on the other jaw's (no
        FDI), ``ct.teeth`` is empty, ``vertex_fdi`` is 1 on the crowns and 0 on the gum.
    """
    if jaw not in ("upper", "lower"):
        raise ValueError(f"jaw must be 'upper' or 'lower', not {jaw!r}")
    from skimage.measure import marching_cubes

    affine = np.asarray(affine, np.float64)
    spacing = np.linalg.norm(affine[:3, :3], axis=0)
    teeth = np.isin(labels, [k for k, v in classes.items() if v == "tooth"])
    z = (np.indices(teeth.shape).reshape(3, -1).T @ affine[:3, :3].T)[:, 2].reshape(teeth.shape)
    z = z + affine[2, 3]
    s_ax = int(np.argmax(np.abs(affine[2, :3])))
    if jaw_labels:
        jaws = {
            j: np.isin(labels, [k for k, v in jaw_labels.items() if v == j])
            for j in ("upper", "lower")
        }
    else:
        z_occ = occlusal_level(teeth, z)
        jaws = {"upper": teeth & (z > z_occ), "lower": teeth & (z < z_occ)}
    mine = jaws[jaw]
    if mine.sum() * np.prod(spacing) < 100.0:
        raise ValueError(f"the label map has no {jaw} teeth")
    # crowns: within crown_mm of the local crown tip, in both jaws (the enamel of the CT)
    tips = {
        j: _local_tip(m, z, -1.0 if j == "upper" else 1.0, s_ax, spacing) for j, m in jaws.items()
    }
    crowns = np.zeros(teeth.shape, bool)
    for j, m in jaws.items():
        sg = -1.0 if j == "upper" else 1.0
        crowns |= m & (sg * z > np.expand_dims(tips[j], s_ax) - crown_mm)
    vol, _ = phantom_from_label_map(labels, affine, classes, seed=seed, crowns=crowns)
    sign = -1.0 if jaw == "upper" else 1.0  # occlusal height = sign * z
    outside = ndi.distance_transform_edt(~mine, sampling=spacing)
    tooth_sdf = (outside - ndi.distance_transform_edt(mine, sampling=spacing)).astype(np.float32)
    gum_top = np.expand_dims(tips[jaw], s_ax) - crown_mm  # occlusal height of the gum's top
    gum_sdf = np.maximum(outside - gum_mm, sign * z - gum_top).astype(np.float32)
    # the scan's grid: the jaw's teeth and gum, from above the crowns to below the border
    keep = (tooth_sdf < 1.0) | (gum_sdf < 1.0)
    keep &= sign * z > gum_top - border_mm - 4.0
    idx = np.argwhere(keep)
    corners = np.array([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)], np.float64) * (
        idx.max(0) - idx.min(0) + 1
    ) + idx.min(0)
    world = corners @ affine[:3, :3].T + affine[:3, 3]
    lo, hi = world.min(0) - 1.0, world.max(0) + 1.0
    axes = [np.arange(a + res_mm / 3.0, b, res_mm) for a, b in zip(lo, hi, strict=True)]
    shape = tuple(len(a) for a in axes)
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    ijk = (g - affine[:3, 3]) @ np.linalg.inv(affine[:3, :3]).T
    far = np.float32(5.0)
    ft = ndi.map_coordinates(tooth_sdf, ijk.T, order=1, mode="constant", cval=far)
    fg = ndi.map_coordinates(gum_sdf, ijk.T, order=1, mode="constant", cval=far)
    del ijk
    hz = sign * g[:, 2]
    floor = float(gum_top.min()) - border_mm - 3.0
    field = np.maximum(np.minimum(ft, fg), floor - hz).reshape(shape).astype(np.float32)
    field = np.pad(field, 1, constant_values=far)
    v, fc, _, _ = marching_cubes(field, 0.0, spacing=(res_mm,) * 3, allow_degenerate=False)
    v = v.astype(np.float64) + (np.array([a[0] for a in axes]) - res_mm)
    fc = fc.astype(np.int64)
    vi = (v - affine[:3, 3]) @ np.linalg.inv(affine[:3, :3]).T
    dt = ndi.map_coordinates(tooth_sdf, vi.T, order=1, mode="constant", cval=far)
    dg = ndi.map_coordinates(gum_sdf, vi.T, order=1, mode="constant", cval=far)
    lab = (dt <= dg).astype(np.int16)
    rng = np.random.default_rng(None if pose_seed is None else 20_000 + pose_seed)
    top_min = float(np.percentile(gum_top[np.isfinite(gum_top)], 5.0))
    noisy, fc, lab, clean, m, scale = finish_scan(
        v, fc, lab, jaw, top_min, rng, np.eye(3), pose_seed is not None, border_mm, holes, noise_mm
    )
    truth = np.where(mine, 1, np.where(teeth, 2, 0)).astype(np.int16)
    ct = Phantom(vol, truth, {})
    return PhantomPair(ct, noisy, fc, lab, clean, m, scale, jaw)
