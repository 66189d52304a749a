"""Over-split teeth: an unnumbered region cut from a tooth's body joins it (issue 13).

Phantom D of ``benchmarks/bench_ct.py --stress`` (broad crown contacts) had a third molar
split in two by the watershed; the distal half was the seventeenth region of the lower
jaw, got no number and was dropped (Dice 0.60). These tests pin the interface measure
against analytic areas and the absorption rule on shapes with a known answer.
"""

from __future__ import annotations

import numpy as np
import pytest

from toothseg.ct.teeth import absorb_regions, interface_areas, merge_split_teeth


@pytest.mark.parametrize("spacing", [(0.3, 0.3, 0.3), (0.25, 0.4, 0.5)])
def test_interface_area_of_two_boxes_is_their_shared_face(spacing: tuple) -> None:
    sp = np.asarray(spacing)
    n = np.round(np.array([12.0, 6.0, 5.0]) / sp).astype(int)  # a 12 x 6 x 5 mm block
    lab = np.zeros(n + 4, np.int32)
    half = n[0] // 2
    lab[2 : 2 + half, 2:-2, 2:-2] = 1
    lab[2 + half : 2 + n[0], 2:-2, 2:-2] = 2
    areas = interface_areas(lab, sp)
    assert set(areas) == {(1, 2)}
    true = (n[1] * sp[1]) * (n[2] * sp[2])  # the face across axis 0
    assert abs(areas[(1, 2)] - true) <= 1e-9 * true


def _ball(shape: tuple, c: np.ndarray, r: float, sp: float) -> np.ndarray:
    g = np.indices(shape).transpose(1, 2, 3, 0) * sp
    return np.linalg.norm(g - c, axis=-1) <= r


def test_a_half_tooth_joins_its_tooth_and_a_touching_neighbour_does_not() -> None:
    sp = 0.3
    shape = (90, 50, 50)
    c1, c2 = np.array([7.5, 7.5, 7.5]), np.array([16.9, 7.5, 7.5])  # 5 mm balls, 0.6 mm overlap
    a, b = _ball(shape, c1, 5.0, sp), _ball(shape, c2, 5.0, sp)
    lab = np.zeros(shape, np.int32)
    lab[a] = 1
    lab[b & ~a] = 2
    # tooth 1 cut through its body: its far half is region 3
    x = np.indices(shape)[0] * sp
    lab[(lab == 1) & (x < c1[0])] = 3
    # region 4: a separate object 1 mm away from tooth 2 (it never touches)
    c4 = np.array([24.0, 7.5, 7.5])
    lab[_ball(shape, c4, 1.5, sp)] = 4
    out, grown = absorb_regions(lab, np.full(3, sp), orphans=[3, 4], keep=[1, 2])
    assert grown == {1}
    assert (out[lab == 3] == 1).all()  # the half joined its tooth
    assert (out[lab == 4] == 4).all()  # the separate object is left as it was
    assert (out[lab == 2] == 2).all()
    # the same half offered only to the touching neighbour: the contact is no cut
    lab2 = lab.copy()
    lab2[lab2 == 1] = 2  # now 3 touches only region 2 through the cut face ...
    lab2[(lab == 2)] = 5  # ... and region 5 is the neighbour ball
    out2, grown2 = absorb_regions(lab2, np.full(3, sp), orphans=[5], keep=[2])
    assert grown2 == set() and (out2 == lab2).all()


def test_a_tooth_cut_in_two_is_joined_and_two_touching_teeth_are_not() -> None:
    sp = 0.3
    shape = (90, 50, 50)
    c1, c2 = np.array([7.5, 7.5, 7.5]), np.array([16.9, 7.5, 7.5])  # 5 mm balls, 0.6 mm overlap
    a, b = _ball(shape, c1, 5.0, sp), _ball(shape, c2, 5.0, sp)
    lab = np.zeros(shape, np.int32)
    lab[a] = 1
    lab[b & ~a] = 2
    x = np.indices(shape)[0] * sp
    lab[(lab == 1) & (x < c1[0])] = 3  # tooth 1's far half
    out = merge_split_teeth(lab, np.full(3, sp))
    assert out.max() == 2  # three regions, two teeth
    assert len(np.unique(out[(lab == 1) | (lab == 3)])) == 1  # the halves are one
    assert (out[lab == 2] != out[lab == 1][0]).all()  # the neighbour stays apart
    untouched = lab.copy()
    untouched[untouched == 3] = 1
    assert (merge_split_teeth(untouched, np.full(3, sp)) == untouched).all()
