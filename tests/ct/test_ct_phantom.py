"""The phantom generator knows its truth: anatomy, materials and geometry it claims."""

from __future__ import annotations

import numpy as np
import pytest

from toothseg.ct.phantom import ALL_FDI, LOWER_TYPES, UPPER_TYPES, make_phantom


@pytest.fixture(scope="module")
def two_molars():
    keep = {16, 46}
    return make_phantom(
        spacing=(0.35, 0.4, 0.45),
        missing=tuple(c for c in ALL_FDI if c not in keep),
        noise_hu=0.0,
        psf_mm=0.0,
        streak_hu=0.0,
        supersample=1,
        seed=2,
    )


def test_shape_spacing_and_truth_labels(two_molars):
    ph = two_molars
    np.testing.assert_allclose(ph.volume.spacing, [0.35, 0.4, 0.45])
    assert set(np.unique(ph.labels)) == {0, 16, 46}
    assert ph.labels.shape == ph.volume.shape
    assert ph.teeth[16].n_roots == len(UPPER_TYPES[6][4]) == 3
    assert ph.teeth[46].n_roots == len(LOWER_TYPES[6][4]) == 2


def test_materials_enamel_over_dentin_pulp_bone_gap(two_molars):
    ph = two_molars
    v = ph.volume.data
    for code in (16, 46):
        t = ph.teeth[code]
        inside = v[ph.labels == code]
        assert (inside == 2900).sum() > 0.05 * inside.size  # enamel
        assert (inside == 1800).sum() > 0.4 * inside.size  # dentin, the bulk
        assert (inside == 60).sum() > 0  # pulp
        # along the axis: the crown tip side is enamel, the root side is in bone
        tip = t.cej + t.axis * (t.crown_height_mm - 0.4)
        ijk = np.round(ph.volume.index(tip[None])[0]).astype(int)
        assert v[tuple(ijk)] == 2900
        mid_root = t.cej - t.axis * 0.5 * t.root_length_mm
        near = np.round(ph.volume.index(mid_root[None])[0]).astype(int)
        box = v[tuple(slice(max(i - 12, 0), i + 12) for i in near)]
        assert (box == 650).any() and (box == 1150).any()  # cancellous, cortical / lamina
        assert (box == 30).any()  # periodontal gap


def test_root_length_and_apex_are_consistent(two_molars):
    for t in two_molars.teeth.values():
        depth = float(np.dot(t.cej - t.apex, t.axis))
        assert depth == pytest.approx(t.root_length_mm, abs=1e-6)
        assert 9.0 < t.root_length_mm < 17.0 and 6.0 < t.crown_height_mm < 9.0
        # the apex voxel is tooth, 1 mm beyond it is not
        lab = two_molars.labels
        inside = np.round(two_molars.volume.index((t.apex + t.axis * 0.4)[None])[0]).astype(int)
        beyond = np.round(two_molars.volume.index((t.apex - t.axis * 1.0)[None])[0]).astype(int)
        assert lab[tuple(inside)] == t.fdi
        assert lab[tuple(beyond)] == 0


def test_upper_crowns_point_down_lower_up(two_molars):
    assert two_molars.teeth[16].axis[2] < -0.9
    assert two_molars.teeth[46].axis[2] > 0.9
    # patient right is +x in RAS: quadrants 1 and 4 lie on the right of the midline (x = 0)
    assert two_molars.teeth[16].cej[0] > 10 and two_molars.teeth[46].cej[0] > 10
