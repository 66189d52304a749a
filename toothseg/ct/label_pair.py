"""CT + intraoral-scan pairs built on a real CBCT label map (issue 14 test data).

The CT is :func:`toothseg.ct.label_phantom.phantom_from_label_map` (real tooth, root and
bone shapes, assigned intensities). The optical scan is the surface a scanner would see of
one jaw: the crowns of that jaw's teeth above a gum, with the border, holes, pose and noise
of :func:`toothseg.ct.optical_phantom.finish_scan`.

* Frame: where the map does not tell the jaws apart, heights are measured along the normal
  of the occlusal plane (the plane of least tooth area between the jaws, tilted with the
  head: :func:`~toothseg.ct.numbering.occlusal_plane`), and the scan is built in that
  levelled frame, then turned back; otherwise along the world S axis.
* Jaws: the map's own upper / lower tooth labels where it has them, else the teeth on either
  side of the occlusal plane.
* Crowns: the teeth within ``crown_mm`` of the local crown tip (the highest occlusal point
  of the jaw's teeth within 3 mm, smoothed along the arch). The CT's enamel is their outer
  1.2 mm (the label map has no enamel), so the CT shows a crown-root junction there.
* Gum: a sleeve ``gum_mm`` thick around the jaw's teeth, up to the crowns' lower end, so
  the crowns stand out of it as the scanner sees them. Where that would leave the scan in
  pieces (missing teeth), the sleeve is drawn round the teeth closed over ``bridge_mm`` (a
  morphological closing, by distance transforms), so that it is one ridge along the arch
  across the gaps, as a real gum is.
* Surface: the zero level of ``min(tooth SDF, gum SDF)``, the SDFs from distance transforms
  in mm on the label map's grid, sampled trilinearly on the scan's own grid (``res_mm``,
  shifted a third of a cell against the CT's) and triangulated by marching cubes.

Truth: the transform (``matrix``), and per scan vertex 1 on a tooth, 0 on the gum. The label
maps do not tell the teeth apart, so there is no per-tooth truth.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage as ndi

from toothseg.ct.label_phantom import phantom_from_label_map
from toothseg.ct.numbering import occlusal_plane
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
    bridge_mm: float | None = None,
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
    bridge_mm : radius of the closing of the teeth the gum is drawn round, mm; None: none
        where the sleeve is one piece (with the crowns), else the first of 6, 9, 12 mm that
        makes it one.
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
    # the levelled frame: rows x (towards R), y, n (the occlusal plane's normal, towards S);
    # a map whose labels tell the jaws apart keeps the world S axis (the crowns' column-wise
    # tips below are measured along the grid's S columns: tilted by 10° on PostDentalSurgery,
    # they put its proclined incisors' enamel 5 mm too deep)
    if jaw_labels:
        normal, level = np.array([0.0, 0.0, 1.0]), 0.0
    else:
        pts = np.argwhere(teeth) @ affine[:3, :3].T + affine[:3, 3]
        normal, level, _ = occlusal_plane(pts)
    ex = np.array([1.0, 0.0, 0.0]) - normal * normal[0]
    ex /= np.linalg.norm(ex)
    frame = np.stack([ex, np.cross(normal, ex), normal])
    # z: the height of each voxel above the occlusal plane (mm)
    z = (np.indices(teeth.shape).reshape(3, -1).T @ (affine[:3, :3].T @ normal)).reshape(
        teeth.shape
    ) + (float(affine[:3, 3] @ normal) - level)
    s_ax = int(np.argmax(np.abs(affine[:3, :3].T @ normal)))
    if jaw_labels:
        jaws = {
            j: np.isin(labels, [k for k, v in jaw_labels.items() if v == j])
            for j in ("upper", "lower")
        }
    else:
        jaws = {"upper": teeth & (z > 0.0), "lower": teeth & (z < 0.0)}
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
    # the gum: a sleeve round the teeth, or round the teeth closed over a bridge (dilated,
    # then eroded, by distances) where the sleeve alone would leave the scan in pieces
    tried = (0.0, 6.0, 9.0, 12.0) if bridge_mm is None else (float(bridge_mm),)
    scanned = sign * z > gum_top - border_mm
    for bridge in tried:
        if bridge > 0:
            ridge = ndi.distance_transform_edt(outside < bridge, sampling=spacing) > bridge
            ridge_out = ndi.distance_transform_edt(~(ridge | mine), sampling=spacing)
            del ridge
        else:
            ridge_out = outside
        gum_sdf = np.maximum(ridge_out - gum_mm, sign * z - gum_top).astype(np.float32)
        del ridge_out
        pieces, n = ndi.label(((gum_sdf < 0) | mine) & scanned)
        sizes = np.bincount(pieces.ravel())[1:]
        del pieces
        if n and (sizes >= 0.05 * sizes.sum()).sum() == 1:
            break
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
    hz = sign * (g @ normal - level)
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
    # finish_scan works in the levelled frame (its z is the height + level) and turns the
    # scan back into the CT's world
    noisy, fc, lab, clean, m, scale = finish_scan(
        v @ frame.T,
        fc,
        lab,
        jaw,
        top_min + sign * level,
        rng,
        frame.T,
        pose_seed is not None,
        border_mm,
        holes,
        noise_mm,
    )
    truth = np.where(mine, 1, np.where(teeth, 2, 0)).astype(np.int16)
    ct = Phantom(vol, truth, {})
    return PhantomPair(ct, noisy, fc, lab, clean, m, scale, jaw)
