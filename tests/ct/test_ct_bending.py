"""Paper 002 §3.2: the bending function (Eq. 6) and region growing to the concave crease.

Analytic truth: a folded sheet has ``H = ±(1 - cos θ) / 2`` on its fold, and a spherical cap
standing on a plane (a crown on the gum) meets it on a circle. Resolutions 0.1-0.3 mm and
scanner noise of 10 µm, as the scans come.
"""

from __future__ import annotations

import numpy as np
import pytest

from toothseg.ct.bending import (
    bending,
    bending_segmentation,
    grow_regions,
    smoothing_iterations,
)


def grid_mesh(step: float, half: float) -> tuple[np.ndarray, np.ndarray]:
    """A square grid of side ``2 half`` mm at ``step`` mm, faces counter-clockwise from +z."""
    n = int(round(2 * half / step)) + 1
    x = np.linspace(-half, half, n)
    gx, gy = np.meshgrid(x, x, indexing="ij")
    v = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], 1)
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    a = (i * n + j).ravel()
    b, c, d = a + n, a + n + 1, a + 1
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return v, f


@pytest.mark.parametrize("theta_deg", [20.0, 60.0])
def test_the_fold_of_a_sheet_has_the_bending_of_eq6(theta_deg: float) -> None:
    v, f = grid_mesh(0.25, 3.0)
    t = np.radians(theta_deg)
    for sign in (1.0, -1.0):  # +1: both halves rise (a valley, concave), -1: a ridge
        w = v.copy()
        w[:, 2] = sign * np.abs(w[:, 0]) * np.tan(t / 2)
        g, h = bending(w, f, smooth_mm=0.0)
        c = g.centroids
        across = (c[g.fa, 0] * c[g.fb, 0]) < 0  # the two faces lie on both sides of x = 0
        flat = (np.abs(c[g.fa, 0]) > 0.5) & (np.abs(c[g.fb, 0]) > 0.5)
        want = sign * (1.0 - np.cos(t)) / 2.0
        assert np.allclose(h[across], want, atol=1e-9)
        assert np.abs(h[flat]).max() < 1e-9


def cap_scene(step: float, noise_mm: float, seed: int = 0) -> tuple[np.ndarray, ...]:
    """A spherical cap (radius 5 mm, base radius 4 mm) on a plane: vertices, faces and the
    truth (1 on the cap)."""
    v, f = grid_mesh(step, 8.0)
    r = np.hypot(v[:, 0], v[:, 1])
    on = r < 4.0
    v[on, 2] = np.sqrt(25.0 - r[on] ** 2) - 3.0
    rng = np.random.default_rng(seed)
    v[:, 2] += rng.normal(0.0, noise_mm, len(v))
    return v, f, on.astype(np.int64)


@pytest.mark.parametrize(("step", "noise"), [(0.1, 0.0), (0.1, 0.01), (0.25, 0.01), (0.3, 0.0)])
def test_growth_meets_on_the_crease_whatever_the_markers(step: float, noise: float) -> None:
    v, f, _ = cap_scene(step, noise)
    c = v[f].mean(1)
    rc = np.hypot(c[:, 0], c[:, 1])
    seeds = np.full(len(f), -1, np.int64)
    seeds[rc < 0.8] = 1  # the crown's marker near its top: 3.8 mm of arc to the crease
    seeds[rc > 5.0] = 0  # the gum's markers 1 mm from it
    # without the crease cost the gum's front runs 1.4 mm up the crown before they meet
    plain = grow_regions(v, f, seeds, crease_mm=0.0)
    assert (plain[(rc > 3.0) & (rc < 3.8)] == 0).all()
    grown = grow_regions(v, f, seeds)
    tooth = grown == 1
    assert (grown >= 0).all()
    # with it, they meet on the crease: within the smoothing length (0.3 mm) plus one face
    ring = np.abs(rc - 4.0) < 0.3 + step
    assert tooth[(rc < 4.0) & ~ring].all()
    assert not tooth[(rc > 4.0) & ~ring].any()


@pytest.mark.parametrize(("step", "noise"), [(0.1, 0.01), (0.25, 0.01)])
def test_a_too_wide_first_labelling_shrinks_onto_the_crown(step: float, noise: float) -> None:
    v, f, _ = cap_scene(step, noise, seed=1)
    r = np.hypot(v[:, 0], v[:, 1])
    first = (r < 4.6).astype(np.int64) * 11  # 0.6 mm of gum taken as crown (tooth 11)
    out = bending_segmentation(v, f, first)
    assert set(np.unique(out)) <= {0, 11}
    # the border moved onto the crease (r = 4 mm): within the smoothing length plus one edge
    tol = 0.3 + step
    assert r[out == 11].max() < 4.0 + tol < r[first == 11].max()
    assert r[out == 0].min() > 4.0 - tol
    assert (out[r < 4.0 - tol] == 11).all() and (out[r > 4.0 + tol] == 0).all()


def test_smoothing_length_is_physical() -> None:
    for step in (0.1, 0.2):
        v, f = grid_mesh(step, 2.0)
        k = smoothing_iterations(v, f, 0.3)
        # (0.3 / edge)² / 0.5, the median edge of this grid being the axis step
        assert k == int(np.ceil((0.3 / step) ** 2 / 0.5))
    v, f = grid_mesh(0.1, 2.0)
    assert smoothing_iterations(v, f, 0.0) == 0


def test_growth_refuses_seeds_of_the_wrong_length() -> None:
    v, f = grid_mesh(0.5, 2.0)
    with pytest.raises(ValueError, match="one entry per face"):
        grow_regions(v, f, np.zeros(3, np.int64))
