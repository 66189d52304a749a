"""Tests of toothseg.refine on analytic surfaces."""

from __future__ import annotations

import numpy as np
import pytest

from toothseg.curvature import mean_curvature
from toothseg.errors import ToothSegError
from toothseg.refine import mesh_edges, refine


def bump_grid(
    centres: list[tuple[float, float]], radius: float = 3.0, h: float = 0.25, size: float = 16.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Height field with paraboloid 'teeth' z = 2 (1 - (r/R)^2) that meet the flat gum
    in a concave crease at r = R.  Returns vertices, faces, true instance per vertex."""
    k = int(round(size / h))
    xs, ys = np.meshgrid(np.arange(k + 1) * h, np.arange(k + 1) * h, indexing="ij")
    x, y = xs.ravel(), ys.ravel()
    z = np.zeros_like(x)
    inst = np.zeros(x.size, np.int64)
    for i, (cx, cy) in enumerate(centres, start=1):
        r2 = ((x - cx) ** 2 + (y - cy) ** 2) / radius**2
        inside = r2 < 1.0
        z = np.where(inside, np.maximum(z, 2.0 * (1.0 - r2)), z)
        inst[inside] = i
    idx = np.arange((k + 1) ** 2).reshape(k + 1, k + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return np.stack([x, y, z], axis=1), f, inst


def shrink(v: np.ndarray, inst: np.ndarray, centres: list[tuple[float, float]], r: float) -> np.ndarray:
    out = np.zeros_like(inst)
    for i, (cx, cy) in enumerate(centres, start=1):
        out[(inst == i) & (np.hypot(v[:, 0] - cx, v[:, 1] - cy) < r)] = i
    return out


def on_crease(v: np.ndarray, centres: list[tuple[float, float]], radius: float = 3.0) -> np.ndarray:
    """Vertices within one grid ring (0.3 mm) of a crease r = R: either label is right."""
    r = np.min([np.hypot(v[:, 0] - cx, v[:, 1] - cy) for cx, cy in centres], axis=0)
    return np.abs(r - radius) < 0.3


def test_curvature_cut_lands_on_the_concave_crease() -> None:
    centres = [(8.0, 8.0)]
    v, f, truth = bump_grid(centres)
    H = mean_curvature(v, f)
    pre = shrink(v, truth, centres, 1.8)
    out = refine(v, f, pre, H, capacity="curvature", band_mm=2.5)
    assert out.dtype == np.int32 and out.shape == truth.shape
    free = on_crease(v, centres)
    assert np.sum((pre != truth) & ~free) > 100
    assert np.array_equal(out[~free], truth[~free])


def test_fcc_improves_but_is_less_exact() -> None:
    centres = [(8.0, 8.0)]
    v, f, truth = bump_grid(centres)
    H = mean_curvature(v, f)
    pre = shrink(v, truth, centres, 1.8)
    out = refine(v, f, pre, H, capacity="fcc", band_mm=2.5)
    free = on_crease(v, centres)
    before = np.sum((pre != truth) & ~free)
    after = np.sum((out != truth) & ~free)
    assert after < 0.6 * before
    # paper 000's ablation: the curvature capacity is better than FCC
    cur = refine(v, f, pre, H, capacity="curvature", band_mm=2.5)
    assert np.sum((cur != truth) & ~free) < after


def test_two_touching_teeth_do_not_overlap_and_stay_connected() -> None:
    centres = [(5.0, 8.0), (10.5, 8.0)]  # crowns 0.5 mm apart
    v, f, truth = bump_grid(centres)
    H = mean_curvature(v, f)
    pre = shrink(v, truth, centres, 2.0)
    out = refine(v, f, pre, H, band_mm=3.0)
    assert set(np.unique(out).tolist()) == {0, 1, 2}
    free = on_crease(v, centres)
    assert np.array_equal(out[~free], truth[~free])
    # every tooth is one connected piece
    e, _ = mesh_edges(f)
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    for t in (1, 2):
        s = (out[e[:, 0]] == t) & (out[e[:, 1]] == t)
        g = csr_matrix((np.ones(s.sum()), (e[s, 0], e[s, 1])), shape=(len(v), len(v)))
        _, cc = connected_components(g, directed=False)
        assert len(np.unique(cc[out == t])) == 1


def test_band_rings_and_inward_band() -> None:
    centres = [(8.0, 8.0)]
    v, f, truth = bump_grid(centres)
    H = mean_curvature(v, f)
    pre = shrink(v, truth, centres, 2.0)
    free = on_crease(v, centres)
    out = refine(v, f, pre, H, band_rings=8)
    assert np.array_equal(out[~free], truth[~free])
    # a mask that spills 0.75 mm onto the gum is pulled back with an inward band
    big = shrink(v, np.ones_like(truth), centres, 3.75)
    out2 = refine(v, f, big, H, band_mm=1.0, inward_mm=2.0)
    assert np.sum((big != truth) & ~free) > 50
    assert np.array_equal(out2[~free], truth[~free])


def test_no_teeth_and_tooth_without_gum_are_unchanged() -> None:
    v, f, truth = bump_grid([(8.0, 8.0)])
    H = mean_curvature(v, f)
    zero = np.zeros_like(truth)
    assert np.array_equal(refine(v, f, zero, H), zero)
    allt = np.ones_like(truth)
    assert np.array_equal(refine(v, f, allt, H), allt)


def test_extreme_curvature_does_not_overflow() -> None:
    centres = [(8.0, 8.0)]
    v, f, truth = bump_grid(centres)
    H = mean_curvature(v, f) * 1e6
    pre = shrink(v, truth, centres, 1.8)
    out = refine(v, f, pre, H)
    free = on_crease(v, centres)
    assert np.array_equal(out[~free], truth[~free])


def test_bad_inputs_raise() -> None:
    v, f, truth = bump_grid([(8.0, 8.0)], size=4.0)
    H = np.zeros(len(v))
    with pytest.raises(ToothSegError):
        refine(v, f, truth, H, capacity="bogus")
    with pytest.raises(ToothSegError):
        refine(v, f, truth[:-1], H)
    with pytest.raises(ToothSegError):
        refine(v, f, truth, H[:-1])
    with pytest.raises(ToothSegError):
        refine(v, f, truth, H, band_mm=-1.0)
    with pytest.raises(ToothSegError):
        refine(v, f, -truth - 1, H)
    with pytest.raises(ToothSegError):
        refine(v, f, truth, np.full(len(v), np.nan))
