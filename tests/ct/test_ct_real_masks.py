"""Phantoms built on the two real CBCT label maps of ../shared/data/ct-masks (skip if absent)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from toothseg.ct.evaluate import dice
from toothseg.ct.label_phantom import phantom_from_label_map
from toothseg.ct.numbering import occlusal_plane
from toothseg.ct.pipeline import reconstruct

ROOT = Path(__file__).resolve().parents[2]
MASKS = Path(os.environ.get("TOOTHSEG_SHARED", ROOT.parent / "shared")) / "data" / "ct-masks"


def _load(name: str):
    path = MASKS / name
    if not path.exists():
        pytest.skip(
            f"real CBCT label maps not available: {path} is absent (needs ../shared "
            "beside the checkout)"
        )
    import nibabel as nib

    img = nib.load(str(path))
    return np.asarray(img.dataobj), img.affine


def test_dbt1_label_map_phantom_union_dice():
    """DBT1_0002 (0.25 mm, LAS): resampled to 0.5 mm here to stay fast (the benchmark: 0.25)."""
    lab, aff = _load("DBT1_0002.nii.gz")
    # 0.5 mm, and the patient's left half only (x index beyond the middle is patient left in LAS)
    lab = (lab[::2, ::2, ::2] > 0).astype(np.int16)
    aff = aff.copy()
    aff[:3, :3] = aff[:3, :3] * 2
    half = lab.shape[0] // 2 - 8
    lab = lab[half:]
    aff[:3, 3] = aff[:3, 3] + aff[:3, 0] * half
    vol, truth = phantom_from_label_map(lab, aff, {1: "tooth"}, seed=1)
    res = reconstruct(vol)
    assert len(res.teeth) >= 8
    assert dice(truth, res.fdi_volume() > 0) > 0.85
    assert all(t.watertight and t.manifold for t in res.teeth)


def test_dbt1_teeth_lie_in_the_jaw_their_number_says():
    """DBT1_0002's head is pitched by ~18°: each tooth lies on the side of the map's occlusal
    plane (found on the truth mask) that its number says, its crown facing the other jaw.

    The patient's right half at the map's own 0.25 mm: there the enamel turned two molars'
    axes the wrong way, and the axes put them in the wrong jaw, before the pipeline split
    the jaws at its own occlusal plane.
    """
    lab, aff = _load("DBT1_0002.nii.gz")
    lab = (lab[: lab.shape[0] // 2 + 16] > 0).astype(np.int16)  # LAS: low x index = right
    vol, truth = phantom_from_label_map(lab, aff, {1: "tooth"}, seed=1)
    res = reconstruct(vol)
    assert len(res.teeth) >= 12
    normal, level, strength = occlusal_plane(np.argwhere(truth) @ aff[:3, :3].T + aff[:3, 3])
    assert strength > 0.5 and np.degrees(np.arccos(normal[2])) > 10.0
    for t in res.teeth:
        vox = np.argwhere(res.labels == t.label) + res.offset
        above = float(((vox @ aff[:3, :3].T + aff[:3, 3]) @ normal > level).mean())
        upper = t.fdi // 10 in (1, 2)
        assert (above if upper else 1.0 - above) > 0.75, (t.fdi, above)
        assert (t.axis_direction @ normal < 0) == upper, (t.fdi, t.axis_direction)


def test_a_scan_pair_on_the_real_label_map_has_the_jaws_crowns_above_its_gum():
    """Issue 14's pairs on real anatomy: the scan of the lower jaw of PostDentalSurgery."""
    from toothseg.ct.label_pair import pair_from_label_map

    lab, aff = _load("PostDentalSurgery_Segmentation.nii.gz")
    lab = np.asarray(lab).astype(np.int16)
    teeth = np.isin(lab, [3, 4])
    idx = np.argwhere(teeth)
    lo, hi = np.maximum(idx.min(0) - 24, 0), np.minimum(idx.max(0) + 25, lab.shape)
    lab = lab[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
    aff = aff.copy()
    aff[:3, 3] = aff[:3, :3] @ lo + aff[:3, 3]
    classes = {1: "bone", 2: "bone", 3: "tooth", 4: "tooth", 5: "canal"}
    pair = pair_from_label_map(
        lab, aff, classes, jaw="lower", jaw_labels={3: "upper", 4: "lower"}, res_mm=0.4
    )
    assert pair.jaw == "lower"
    # the truth: this jaw's teeth are 1, the other jaw's 2, and they do not overlap
    assert ((pair.ct.labels == 1) == (lab == 4)).all()
    assert ((pair.ct.labels == 2) == (lab == 3)).all()
    # a similarity: R^T R = s^2 I
    r = pair.matrix[:3, :3]
    assert np.allclose(r.T @ r, pair.scale**2 * np.eye(3), atol=1e-9)
    assert abs(pair.scale - 1.0) <= 0.05
    # crowns and gum both present; the crown vertices lie on the lower teeth's surface
    crown = pair.vertex_fdi == 1
    assert 0.15 < crown.mean() < 0.85
    from scipy import ndimage as ndi

    inv = np.linalg.inv(pair.matrix)
    world = pair.clean_vertices @ inv[:3, :3].T + inv[:3, 3]
    sp = np.linalg.norm(aff[:3, :3], axis=0)
    sdf = ndi.distance_transform_edt(lab != 4, sampling=sp) - ndi.distance_transform_edt(
        lab == 4, sampling=sp
    )
    ijk = (world - aff[:3, 3]) @ np.linalg.inv(aff[:3, :3]).T
    d = ndi.map_coordinates(sdf, ijk.T, order=1)
    assert np.percentile(np.abs(d[crown]), 95) < 0.5  # mm, on the lower crowns
    assert np.percentile(d[~crown], 50) > 0.5  # the gum stands off the teeth
    # the lower crowns point up (+S): the crown vertices lie above the gum's
    assert np.median(world[crown, 2]) > np.median(world[~crown, 2])
