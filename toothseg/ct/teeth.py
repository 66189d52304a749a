"""Teeth one by one in a CT volume: tooth mask, separation, level-set roots, measurements.

1. ``mask``: the lightly smoothed volume above the histogram threshold, fragments under
   ``min_fragment_mm3`` dropped, pulp and canals filled (3-D, then slice by slice).
2. Separation of touching teeth and of the two jaws: a seeded watershed on the negated,
   smoothed Euclidean distance to the mask's border (in mm). Seeds are the h-maxima of
   the distance (one per crown: two crowns meet in a neck at their contact, whose
   distance value is lower than either crown's core by more than ``h_mm``).
3. Roots (paper 002 §3.4), :func:`slice_level_set_roots` (the default): morphological
   Chan-Vese in planes across each tooth's long axis, from inside the root towards the
   apex, each plane started from the previous one's contour; it follows the faint root tip
   that the threshold loses and stops where the tooth ends. :func:`level_set_roots` is the
   3-D alternative: a morphological geodesic active contour per tooth, grow only, within
   ``root_reach_mm`` of the watershed region and never into a neighbour.
4. Measurements per tooth (world mm): the long axis is the first principal axis of the
   tooth's voxels, pointing from the apex to the enamel; the crown-root junction is the
   cemento-enamel junction, the lowest axial level of the tooth's enamel (HU above the
   enamel threshold, within 1.5 mm of the tooth's surface); the apex is the tooth's
   deepest point along the axis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage as ndi

#: fragments of the mask below this volume are noise, not teeth
MIN_FRAGMENT_MM3 = 8.0
#: a tooth is at least this big (a small lower incisor is ~250 mm³)
MIN_TOOTH_MM3 = 40.0


@dataclass
class ToothRegion:
    """One segmented tooth before numbering.

    Attributes
    ----------
    label : int, index in the label volume (1..n).
    bbox : (2, 3) int, [start, stop) voxel box in the analysed crop.
    volume_mm3 : float
    centroid : (3,) world mm
    axis : (3,) unit, apex -> crown
    apex : (3,) world mm
    cej : (3,) world mm, point on the axis at the crown-root junction
    root_length_mm, crown_height_mm : float
    has_enamel : bool, whether the axis sign came from the enamel
    """

    label: int
    bbox: np.ndarray
    volume_mm3: float
    centroid: np.ndarray
    axis: np.ndarray
    apex: np.ndarray
    cej: np.ndarray
    root_length_mm: float
    crown_height_mm: float
    has_enamel: bool


def tooth_mask(
    smoothed: np.ndarray,
    threshold: float,
    spacing: np.ndarray,
    min_fragment_mm3: float = MIN_FRAGMENT_MM3,
    fill_axis: int = 2,
) -> np.ndarray:
    """Binary tooth mask (I, J, K) bool: above ``threshold``, small fragments dropped,
    enclosed pulp filled in 3-D and in the slices across ``fill_axis``.
    """
    mask = smoothed > threshold
    lab, n = ndi.label(mask)
    if n:
        sizes = np.bincount(lab.ravel())[1:] * float(np.prod(spacing))
        keep = np.concatenate([[False], sizes >= min_fragment_mm3])
        mask = keep[lab]
    mask = ndi.binary_fill_holes(mask)
    st = np.zeros((3, 3, 3), bool)
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            if abs(dx) + abs(dy) <= 1:
                p = [1 + dx, 1 + dy]
                p.insert(fill_axis, 1)
                st[tuple(p)] = True
    result: np.ndarray = ndi.binary_fill_holes(mask, structure=st)
    return result


def separate_teeth(
    mask: np.ndarray, spacing: np.ndarray, h_mm: float = 0.45, smooth_mm: float = 0.4
) -> np.ndarray:
    """Seeded watershed of the tooth mask into teeth.

    Parameters
    ----------
    mask : (I, J, K) bool
    spacing : (3,) mm
    h_mm : depth a distance maximum must have to seed its own tooth.
    smooth_mm : Gaussian sigma applied to the distance map.

    Returns
    -------
    (I, J, K) int32 labels 1..n, 0 outside the mask.
    """
    from skimage.morphology import h_maxima
    from skimage.segmentation import watershed

    dist = ndi.distance_transform_edt(mask, sampling=spacing).astype(np.float32)
    if smooth_mm > 0:
        dist = ndi.gaussian_filter(dist, smooth_mm / spacing)
        dist[~mask] = 0.0
    # seeds on a grid of about 0.5 mm (h-maxima is the slow step), watershed at full size
    f = np.maximum(1, np.round(0.5 / spacing).astype(int))
    coarse = dist[:: f[0], :: f[1], :: f[2]]
    q = np.round(coarse / 0.05).astype(np.int32)
    peaks = h_maxima(q, max(1, int(round(h_mm / 0.05)))).astype(bool) & (coarse > 0)
    small, _ = ndi.label(peaks, structure=np.ones((3, 3, 3), bool))
    markers = np.zeros(mask.shape, np.int32)
    markers[:: f[0], :: f[1], :: f[2]] = small
    markers[~mask] = 0
    labels = watershed(-dist, markers, mask=mask)
    result: np.ndarray = labels.astype(np.int32)
    return result


def clean_regions(
    labels: np.ndarray, spacing: np.ndarray, min_tooth_mm3: float = MIN_TOOTH_MM3
) -> np.ndarray:
    """Keep each label's largest connected piece; fold smaller pieces and too-small teeth
    into the label they touch most (or drop them when they touch none).
    """
    out = labels.copy()
    vox = float(np.prod(spacing))
    for _ in range(2):
        objs = ndi.find_objects(out)
        for lab0, sl in enumerate(objs):
            if sl is None:
                continue
            lab = lab0 + 1
            sl = tuple(slice(max(s.start - 1, 0), s.stop + 1) for s in sl)
            sub = out[sl]
            own = sub == lab
            cc, n = ndi.label(own)
            if n > 1:
                sizes = np.bincount(cc.ravel())[1:]
                small = (cc > 0) & (cc != int(np.argmax(sizes)) + 1)
            else:
                small = np.zeros_like(own)
            if own.sum() * vox < min_tooth_mm3:
                small = own
            if not small.any():
                continue
            ring = ndi.binary_dilation(small) & ~small & (sub > 0) & (sub != lab)
            if ring.any():
                target = int(np.bincount(sub[ring]).argmax())
                sub[small] = target
            else:
                sub[small] = 0
            out[sl] = sub
    # relabel 1..n
    uniq = np.unique(out)
    uniq = uniq[uniq > 0]
    lut = np.zeros(int(out.max()) + 1, np.int32)
    lut[uniq] = np.arange(1, len(uniq) + 1)
    result: np.ndarray = lut[out]
    return result


#: an unnumbered region is part of the tooth it touches when their interface area is at
#: least this fraction of the region's volume to the power 2/3 (a cut through a tooth's body
#: is about its cross-section, ratio ~1-1.5; a contact between two crowns is a few mm²)
ABSORB_INTERFACE_RATIO = 0.5


def interface_areas(labels: np.ndarray, spacing: np.ndarray) -> dict[tuple[int, int], float]:
    """Area (mm²) of the interface between every pair of touching labels.

    Parameters
    ----------
    labels : (I, J, K) int, 0 = background.
    spacing : (3,) float voxel size in mm.

    Returns
    -------
    dict ``(a, b) -> mm²`` with ``0 < a < b``: the summed areas of the voxel faces between
    a voxel of ``a`` and a face-adjacent voxel of ``b`` (a staircase estimate).
    """
    sp = np.asarray(spacing, np.float64)
    keys, areas = [], []
    for ax in range(3):
        a = np.moveaxis(labels, ax, 0)
        x, y = a[:-1], a[1:]
        m = (x > 0) & (y > 0) & (x != y)
        lo = np.minimum(x[m], y[m]).astype(np.int64)
        hi = np.maximum(x[m], y[m]).astype(np.int64)
        keys.append(lo * (1 << 31) + hi)
        areas.append(np.full(lo.size, float(np.prod(np.delete(sp, ax)))))
    k = np.concatenate(keys)
    if k.size == 0:
        return {}
    u, inv = np.unique(k, return_inverse=True)
    tot = np.bincount(inv, weights=np.concatenate(areas))
    return {(int(q >> 31), int(q & ((1 << 31) - 1))): float(t) for q, t in zip(u, tot, strict=True)}


#: two regions are one tooth cut in two when their interface area is at least this
#: fraction of the smaller one's volume to the power 2/3. Measured (staircase areas): real
#: contacts 0.4-0.91 on every phantom, broad 0.8 mm contacts and 0.5 mm voxels included; a
#: third molar cut by the watershed 1.44, a central incisor cut at 0.5 mm 2.47
SPLIT_INTERFACE_RATIO = 1.2


def merge_split_teeth(
    labels: np.ndarray, spacing: np.ndarray, ratio: float = SPLIT_INTERFACE_RATIO
) -> np.ndarray:
    """Join regions that share a cut through a tooth's body (before numbering).

    The watershed seeds one region per distance maximum; a broad crown can hold two, and
    the cut between their regions is the tooth's whole cross-section, far broader than any
    contact between two teeth. Pairs whose interface is at least
    ``ratio * min(volume) ** (2/3)`` (mm², mm³) are joined, transitively.

    Parameters
    ----------
    labels : (I, J, K) int32 regions 1..n; spacing : (3,) mm.

    Returns
    -------
    (I, J, K) int32 regions relabelled 1..n' (n' <= n).
    """
    vox = float(np.prod(spacing))
    sizes = np.bincount(labels.ravel()) * vox
    pairs = [
        (a, b)
        for (a, b), ar in interface_areas(labels, spacing).items()
        if ar >= ratio * min(sizes[a], sizes[b]) ** (2.0 / 3.0)
    ]
    if not pairs:
        return labels
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = int(labels.max()) + 1
    pa = np.array(pairs, np.int64)
    graph = coo_matrix((np.ones(len(pa)), (pa[:, 0], pa[:, 1])), shape=(n, n))
    _, comp = connected_components(graph, directed=False)
    comp[0] = -1
    uniq = np.unique(comp[1:])
    lut = np.zeros(n, np.int32)
    lut[1:] = np.searchsorted(uniq, comp[1:]) + 1
    result: np.ndarray = lut[labels]
    return result


def absorb_regions(
    labels: np.ndarray,
    spacing: np.ndarray,
    orphans: list[int],
    keep: list[int],
    ratio: float = ABSORB_INTERFACE_RATIO,
) -> tuple[np.ndarray, set[int]]:
    """Give each orphan region to the kept region it shares the largest interface with.

    An orphan is a region the numbering left without a number (a ninth tooth in a
    quadrant). When its interface with a kept region is a cut through one tooth's body
    (area ``>= ratio * volume ** (2/3)``, both in mm), it is that tooth's over-split part
    and joins it; otherwise it stays out (a separate object, dropped as before).

    Parameters
    ----------
    labels : (I, J, K) int32 regions.
    spacing : (3,) float mm.
    orphans, keep : region labels.

    Returns
    -------
    labels : (I, J, K) int32, the orphans that joined a tooth relabelled to it.
    grown : set of int, the kept labels that received an orphan.
    """
    vox = float(np.prod(spacing))
    areas = interface_areas(labels, spacing)
    sizes = np.bincount(labels.ravel()) * vox
    keep_set = set(keep)
    out = labels.copy()
    grown: set[int] = set()
    for o in orphans:
        best, best_a = 0, 0.0
        for (a, b), ar in areas.items():
            other = b if a == o else a if b == o else 0
            if other in keep_set and ar > best_a:
                best, best_a = other, ar
        if best and best_a >= ratio * sizes[o] ** (2.0 / 3.0):
            out[labels == o] = best
            grown.add(best)
    return out, grown


def level_set_roots(
    smoothed: np.ndarray,
    labels: np.ndarray,
    spacing: np.ndarray,
    threshold: float,
    root_reach_mm: float = 0.3,
    iterations: int = 6,
    balloon: float = 1.0,
    margin_mm: float = 1.5,
    grow_only: bool = True,
) -> np.ndarray:
    """Refine every tooth with a 3-D morphological geodesic active contour.

    Parameters
    ----------
    smoothed : (I, J, K) float32 HU
    labels : (I, J, K) int32 teeth from :func:`separate_teeth`
    spacing : (3,) mm
    threshold : tooth HU threshold; the contour may only cover voxels above
        ``(threshold + bone) / 2`` where bone is the median HU of the crop outside the teeth.
    root_reach_mm : how far (mm) the contour may move from the watershed region.
    iterations, balloon : of :func:`skimage.segmentation.morphological_geodesic_active_contour`.
    grow_only : keep every voxel of the watershed region (the contour only adds).

    Returns
    -------
    (I, J, K) int32 refined labels (each tooth's largest connected piece).
    """
    from skimage.segmentation import (
        inverse_gaussian_gradient,
        morphological_geodesic_active_contour,
    )

    out = labels.copy()
    margin = np.ceil(margin_mm / spacing).astype(int)
    for lab0, sl in enumerate(ndi.find_objects(labels)):
        if sl is None:
            continue
        lab = lab0 + 1
        sl = tuple(
            slice(max(s.start - m, 0), min(s.stop + m, n))
            for s, m, n in zip(sl, margin, labels.shape, strict=True)
        )
        sub_l = labels[sl]
        own = sub_l == lab
        others = (sub_l > 0) & ~own
        img = smoothed[sl]
        bg = img[sub_l == 0]
        bone = float(np.median(bg)) if bg.size else threshold - 600.0
        floor = 0.5 * (threshold + bone)
        reach = ndi.distance_transform_edt(~own, sampling=spacing) <= root_reach_mm
        allowed = reach & ~others & (img > floor)
        norm = np.clip((img - bone) / max(threshold - bone, 1.0), -1.0, 3.0).astype(np.float32)
        g = inverse_gaussian_gradient(norm, alpha=60.0, sigma=1.0)
        # only grow where the intensity is above the tooth threshold at its edge: the edge map
        # is 0 (stops) outside the allowed region
        g = np.where(allowed, g, 0.0)
        ls = morphological_geodesic_active_contour(
            g,
            iterations,
            init_level_set=own.astype(np.int8),
            smoothing=1,
            threshold=0.3,
            balloon=balloon,
        )
        res = ls.astype(bool) & (allowed | own)
        cc, n = ndi.label(res)
        if n > 1:
            res = cc == (int(np.argmax(np.bincount(cc.ravel())[1:])) + 1)
        sub_o = out[sl]
        if not grow_only:
            sub_o[own & ~res] = 0
        sub_o[res & (sub_o == 0)] = lab
        out[sl] = sub_o
    return out


def measure_teeth(
    labels: np.ndarray,
    smoothed: np.ndarray,
    affine: np.ndarray,
    enamel_hu: float,
    offset: np.ndarray,
    vertices: dict[int, np.ndarray] | None = None,
    occlusal: tuple[np.ndarray, float] | None = None,
) -> list[ToothRegion]:
    """Axis, apex, crown-root junction, root length and crown height of every label.

    Parameters
    ----------
    labels : (I, J, K) int32 teeth in a crop of the volume starting at voxel ``offset``.
    smoothed : (I, J, K) float32 HU, the same crop.
    affine : (4, 4) voxel to world mm of the full volume.
    enamel_hu : HU above which a surface voxel counts as enamel.
    vertices : optional label -> (n, 3) world mesh vertices; apex and crown tip are taken
        from them (sub-voxel) when given, else from voxel centres.
    occlusal : optional (normal (3,), level) of the occlusal plane
        (:func:`toothseg.ct.numbering.occlusal_plane`): each axis then points from the apex
        towards the plane (a tooth's crown faces the other jaw), whatever the enamel says.
        Without it, the axis points towards the tooth's enamel, or else towards the centre
        of all the teeth.
    """
    spacing = np.linalg.norm(affine[:3, :3], axis=0)
    vox = float(np.prod(spacing))
    all_idx = np.argwhere(labels > 0)
    global_c = (
        (all_idx + offset) @ affine[:3, :3].T + affine[:3, 3] if len(all_idx) else np.zeros((1, 3))
    )
    center_all = global_c.mean(0)
    out = []
    for lab0, sl in enumerate(ndi.find_objects(labels)):
        if sl is None:
            continue
        lab = lab0 + 1
        own = labels[sl] == lab
        idx = np.argwhere(own) + np.array([s.start for s in sl])
        pts = (idx + offset) @ affine[:3, :3].T + affine[:3, 3]
        c = pts.mean(0)
        cov = np.cov((pts - c).T)
        w, vec = np.linalg.eigh(cov)
        axis = vec[:, 2]
        # enamel: bright voxels near this tooth's surface
        depth = ndi.distance_transform_edt(own, sampling=spacing)
        sub_img = smoothed[sl]
        en = own & (depth <= 1.5) & (sub_img > enamel_hu)
        has_enamel = bool(en.sum() > 0.03 * own.sum())
        if has_enamel:
            en_pts = (np.argwhere(en) + np.array([s.start for s in sl]) + offset) @ affine[
                :3, :3
            ].T + affine[:3, 3]
        if occlusal is not None:
            towards = 1.0 if float(c @ occlusal[0]) < occlusal[1] else -1.0
            if towards * float(axis @ occlusal[0]) < 0:
                axis = -axis
        elif has_enamel:
            if ((en_pts - c) @ axis).mean() < 0:
                axis = -axis
        elif np.dot(center_all - c, axis) < 0:
            axis = -axis
        surf_pts = vertices[lab] if vertices is not None and lab in vertices else pts
        sp_ = (surf_pts - c) @ axis
        lo_i = int(np.argmin(sp_))
        lo, hi = float(sp_[lo_i]), float(sp_.max())
        if has_enamel:
            en_proj = (en_pts - c) @ axis
            # the enamel's lowest level: a low percentile, robust to a few noisy voxels
            cej_level = float(np.percentile(en_proj, 1.0))
        else:
            cej_level = lo + 0.6 * (hi - lo)
        cej_level = float(np.clip(cej_level, lo, hi))
        out.append(
            ToothRegion(
                label=lab,
                bbox=np.array([[s.start for s in sl], [s.stop for s in sl]]),
                volume_mm3=float(own.sum() * vox),
                centroid=c,
                axis=axis,
                apex=surf_pts[lo_i].copy(),
                cej=c + axis * cej_level,
                root_length_mm=cej_level - lo,
                crown_height_mm=hi - cej_level,
                has_enamel=has_enamel,
            )
        )
    return out


def _principal_axis(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c = pts.mean(0)
    _, vec = np.linalg.eigh(np.cov((pts - c).T))
    return c, vec[:, 2]


def slice_level_set_roots(
    smoothed: np.ndarray,
    labels: np.ndarray,
    affine: np.ndarray,
    offset: np.ndarray,
    threshold: float,
    enamel_hu: float,
    start_mm: float = 3.0,
    max_extend_mm: float = 6.0,
    iterations: int = 4,
) -> np.ndarray:
    """Roots slice by slice (paper 002 §3.4): morphological Chan-Vese in planes across
    each tooth's long axis, from inside the root towards the apex, each slice started from
    the previous slice's result.

    Per tooth: the long axis is the principal axis of its voxels, turned to point from the
    enamel to the apex. Slices are sampled (trilinear, pixel = the finest voxel size) every
    pixel along the axis from ``start_mm`` above the region's deepest point down to
    ``max_extend_mm`` below it. In each slice the contour may move at most one pixel
    outwards from the previous one and its area may not grow by more than 10 % (a root
    narrows towards its apex); the tracking stops when the contour vanishes (below
    0.1 mm²) or its mean HU falls below ``(threshold + bone) / 2``. Voxels inside the
    tracked contours are added to the tooth when no other tooth holds them (grow only).

    Parameters
    ----------
    smoothed : (I, J, K) float32 HU crop starting at voxel ``offset`` of the volume.
    labels : (I, J, K) int32 teeth.
    affine : (4, 4) voxel -> world mm of the full volume.

    Returns
    -------
    (I, J, K) int32 labels.
    """
    from skimage.segmentation import morphological_chan_vese

    spacing = np.linalg.norm(affine[:3, :3], axis=0)
    lin = affine[:3, :3]
    origin = affine[:3, 3] + lin @ np.asarray(offset, np.float64)
    inv = np.linalg.inv(lin)
    px = float(spacing.min())
    out = labels.copy()
    bg_all = smoothed[labels == 0]
    bone = (
        float(np.median(bg_all[bg_all > 300.0]))
        if (bg_all > 300.0).sum() > 100
        else threshold - 700.0
    )
    floor = 0.5 * (threshold + bone)
    for lab0, sl in enumerate(ndi.find_objects(labels)):
        if sl is None:
            continue
        lab = lab0 + 1
        idx = np.argwhere(labels[sl] == lab) + np.array([s.start for s in sl])
        pts = idx @ lin.T + origin
        c, axis = _principal_axis(pts)
        vals = smoothed[tuple(idx.T)]
        en = vals > enamel_hu
        if en.sum() > 0.03 * len(vals):
            if ((pts[en] - c) @ axis).mean() > 0:
                axis = -axis  # now towards the apex
        proj = (pts - c) @ axis
        w_deep = float(proj.max())
        e1 = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(axis, e1)
        w_start = w_deep - start_mm
        sel = np.abs(proj - w_start) <= 0.5 * px
        if sel.sum() < 3:
            continue
        # the 2-D window: 6 mm around the tooth's cross-section at the start
        uv = np.stack([(pts[sel] - c) @ e1, (pts[sel] - c) @ e2], 1)
        half = 6.0
        n = int(np.ceil(2 * half / px)) + 1
        g = (np.arange(n) - (n - 1) / 2) * px
        gu, gv = np.meshgrid(g + uv[:, 0].mean(), g + uv[:, 1].mean(), indexing="ij")
        prev = np.zeros((n, n), bool)
        iu = np.clip(np.round((uv[:, 0] - gu[0, 0]) / px).astype(int), 0, n - 1)
        iv = np.clip(np.round((uv[:, 1] - gv[0, 0]) / px).astype(int), 0, n - 1)
        prev[iu, iv] = True
        prev = ndi.binary_closing(prev, iterations=1) | prev
        prev = ndi.binary_fill_holes(prev)
        steps = int(np.ceil((start_mm + max_extend_mm) / px))
        masks = []
        for k in range(steps):
            w = w_start + k * px
            world = c + axis * w + gu[..., None] * e1 + gv[..., None] * e2
            ijk = (world.reshape(-1, 3) - origin) @ inv.T
            img = ndi.map_coordinates(smoothed, ijk.T, order=1, mode="nearest").reshape(n, n)
            norm = np.clip((img - bone) / max(threshold - bone, 1.0), -1.0, 3.0)
            ls = morphological_chan_vese(
                norm, iterations, init_level_set=prev.astype(np.int8), smoothing=1
            )
            res = ls.astype(bool) & ndi.binary_dilation(prev)
            if res.sum() > 1.1 * prev.sum() + 1:
                res = prev & ls.astype(bool)
            if res.sum() * px * px < 0.1 or img[res].mean() < floor:
                break
            masks.append(res)
            prev = res
        if not masks:
            continue
        # voxels of the box around the tracked part, mapped into the slice stack
        w_end = w_start + len(masks) * px
        box_pts = np.array(
            [
                c + axis * w + e1 * a + e2 * b
                for w in (w_start, w_end)
                for a in (gu.min(), gu.max())
                for b in (gv.min(), gv.max())
            ]
        )
        bi = (box_pts - origin) @ inv.T
        lo = np.clip(np.floor(bi.min(0)).astype(int), 0, np.array(labels.shape) - 1)
        hi = np.clip(np.ceil(bi.max(0)).astype(int) + 1, 0, np.array(labels.shape))
        vox = np.stack(
            np.meshgrid(*[np.arange(a, b) for a, b in zip(lo, hi, strict=True)], indexing="ij"), -1
        )
        vox = vox.reshape(-1, 3)
        wp = vox @ lin.T + origin - c
        kk = np.round((wp @ axis - w_start) / px).astype(int)
        ii = np.round((wp @ e1 - gu[0, 0]) / px).astype(int)
        jj = np.round((wp @ e2 - gv[0, 0]) / px).astype(int)
        ok = (kk >= 0) & (kk < len(masks)) & (ii >= 0) & (ii < n) & (jj >= 0) & (jj < n)
        stack = np.stack(masks)
        hit = np.zeros(len(vox), bool)
        hit[ok] = stack[kk[ok], ii[ok], jj[ok]]
        v = vox[hit]
        free = out[tuple(v.T)] == 0
        out[tuple(v[free].T)] = lab
    return out
