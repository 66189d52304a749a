"""A CT-like volume from a real label map (tooth / bone / canal classes, no intensities),
with the degradations of :func:`toothseg.ct.phantom.make_phantom` (point-spread function,
noise): real tooth shapes with a known truth.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage as ndi

from toothseg.ct.numbering import occlusal_plane
from toothseg.io.volume import Volume


def phantom_from_label_map(
    labels: np.ndarray,
    affine: np.ndarray,
    classes: dict[int, str],
    noise_hu: float = 60.0,
    psf_mm: float = 0.3,
    seed: int = 0,
    hu: dict[str, float] | None = None,
    crowns: np.ndarray | None = None,
) -> tuple[Volume, np.ndarray]:
    """CT-like volume from a real label map (no intensities in it).

    Parameters
    ----------
    labels : (I, J, K) integer label map.
    affine : (4, 4) voxel to RAS mm.
    classes : label value -> ``"tooth"``, ``"bone"``, ``"canal"`` (others: soft tissue).
        Without any ``"bone"`` label, bone is synthesised around the roots: the tooth mask
        dilated by 3 mm, outside the crowns' slab (9 mm either side of the occlusal plane,
        :func:`~toothseg.ct.numbering.occlusal_plane`), behind a 0.2 mm periodontal gap.
    noise_hu, psf_mm, seed, hu : as in :func:`toothseg.ct.phantom.make_phantom`.
    crowns : (I, J, K) bool, optional
        Where the teeth are crowns: enamel is then the outer 1.2 mm of the crowns only.
        Without it, enamel is the outer 1.2 mm wherever the tooth is not next to bone,
        which runs down the roots where a map's bone does not wrap them.

    Returns
    -------
    volume : Volume
    teeth : (I, J, K) bool, the tooth truth
    """
    mats = {
        "dentin": 1800.0,
        "enamel": 2900.0,
        "cortical": 1150.0,
        "cancellous": 650.0,
        "canal": 60.0,
        "soft": 40.0,
        "pdl": 30.0,
    }
    mats.update(hu or {})
    rng = np.random.default_rng(seed)
    spacing = np.linalg.norm(np.asarray(affine)[:3, :3], axis=0)
    lab = np.asarray(labels)
    teeth = np.zeros(lab.shape, bool)
    bone = np.zeros(lab.shape, bool)
    canal = np.zeros(lab.shape, bool)
    for value, kind in classes.items():
        m = lab == value
        if kind == "tooth":
            teeth |= m
        elif kind == "bone":
            bone |= m
        elif kind == "canal":
            canal |= m
    out_dist = ndi.distance_transform_edt(~teeth, sampling=spacing)
    if not bone.any():
        bone = (out_dist > 0.2) & (out_dist < 3.0)
        # keep bone off the crowns: the slab around the occlusal plane (least tooth area
        # between the two jaws, tilted with the head) stays soft tissue
        idx = np.argwhere(teeth)
        normal, level, _ = occlusal_plane(idx @ np.asarray(affine)[:3, :3].T + affine[:3, 3])
        hw = np.indices(lab.shape[:3]).reshape(3, -1).T @ (np.asarray(affine)[:3, :3].T @ normal)
        hw = hw.reshape(lab.shape) + float(np.asarray(affine)[:3, 3] @ normal)
        bone &= np.abs(hw - level) > 9.0
    in_dist = ndi.distance_transform_edt(teeth, sampling=spacing)
    vol = np.full(lab.shape, mats["soft"], np.float32)
    bdist = ndi.distance_transform_edt(bone, sampling=spacing)
    vol[bone] = np.where(bdist[bone] < 1.0, mats["cortical"], mats["cancellous"])
    vol[canal] = mats["canal"]
    vol[(out_dist > 0) & (out_dist <= 0.2) & bone] = mats["pdl"]
    # enamel: the outer millimetre of the tooth that is not in bone (crowns)
    if crowns is None:
        near_bone = ndi.binary_dilation(bone, iterations=2)
        enamel = teeth & (in_dist < 1.2) & ~near_bone
    else:
        enamel = teeth & (in_dist < 1.2) & np.asarray(crowns, bool)
    vol[teeth] = mats["dentin"]
    vol[enamel] = mats["enamel"]
    if psf_mm > 0:
        vol = ndi.gaussian_filter(vol, psf_mm / spacing, truncate=3.0)
    if noise_hu > 0:
        vol += rng.normal(0.0, noise_hu, vol.shape).astype(np.float32)
    return Volume(np.round(vol).astype(np.float32), np.asarray(affine, np.float64), "array"), teeth
