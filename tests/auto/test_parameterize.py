"""Harmonic rectangle map: analytic flat cases, zero flips on curved and random surfaces."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial import Delaunay

from toothseg.auto.parameterize import (
    boundary_loop,
    count_flipped,
    harmonic_rectangle,
    signed_areas,
)
from toothseg.errors import NotAJawError


def _grid(nx: int, ny: int, w: float, h: float):
    x = np.linspace(0, w, nx)
    y = np.linspace(0, h, ny)
    X, Y = np.meshgrid(x, y)
    v = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1)
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    f = np.concatenate(
        [np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)]
    )
    return v, f


def test_flat_grid_is_a_valid_embedding() -> None:
    v, f = _grid(81, 21, 40.0, 10.0)
    p = harmonic_rectangle(v, f, aspect=4.0)
    # right triangles: the hypotenuse weights are exactly 0 and get switched to mean-value
    assert p.weights.startswith("cotan+mvc(")
    # the farthest boundary pair of a rectangle is a pair of opposite corners
    corners = {0, 80, 20 * 81, 20 * 81 + 80}
    assert set(p.ends.tolist()) <= corners
    # the two corner triangles that hold a lone corner vertex are ears (3 boundary
    # vertices on one side once the corner is a short-side midpoint): they collapse
    assert p.same_side_chords == 2 and p.flipped == 2
    s = signed_areas(p.uv, f)
    assert (s > 0).sum() == len(f) - 2 and (s >= -1e-15).all()


def test_flat_disk_inside_and_positive() -> None:
    rng = np.random.default_rng(3)
    t = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    ring = np.c_[30 * np.cos(t), 8 * np.sin(t)]
    inner = rng.uniform([-29, -7], [29, 7], (3000, 2))
    inner = inner[(inner[:, 0] / 30) ** 2 + (inner[:, 1] / 8) ** 2 < 0.95]
    xy = np.vstack([ring, inner])
    f = Delaunay(xy).simplices
    v = np.c_[xy, np.zeros(len(xy))]
    p = harmonic_rectangle(v, f)
    assert p.flipped == 0
    assert (
        p.uv[:, 0].min() >= 0
        and p.uv[:, 0].max() <= 4
        and p.uv[:, 1].min() >= 0
        and p.uv[:, 1].max() <= 1
    )
    # the two ends are the tips of the ellipse's long axis
    assert sorted(np.round(np.abs(v[p.ends, 0]), 0).tolist()) == [30.0, 30.0]
    assert np.abs(v[p.ends, 1]).max() < 1.0
    assert np.allclose(p.uv[p.ends[0]], [0, 0.5]) and np.allclose(p.uv[p.ends[1]], [4, 0.5])
    # boundary on the rectangle, interior strictly inside
    b = p.boundary
    on = (
        np.isclose(p.uv[b, 0], 0)
        | np.isclose(p.uv[b, 0], 4)
        | np.isclose(p.uv[b, 1], 0)
        | np.isclose(p.uv[b, 1], 1)
    )
    assert on.all()
    inside = np.setdiff1d(np.arange(len(v)), b)
    assert (p.uv[inside, 0] > 0).all() and (p.uv[inside, 0] < 4).all()


def test_hemisphere_no_flips() -> None:
    s = trimesh.creation.icosphere(subdivisions=4, radius=10.0)
    keep = s.vertices[s.faces].mean(1)[:, 2] > 0.5
    h = trimesh.Trimesh(s.vertices, s.faces[keep], process=False)
    h.remove_unreferenced_vertices()
    # stretch it so it has two clear ends
    v = h.vertices * [3.0, 1.0, 1.0]
    p = harmonic_rectangle(v, h.faces)
    assert p.flipped == 0
    assert count_flipped(p.uv, h.faces) == 0


def test_solvers_agree() -> None:
    s = trimesh.creation.icosphere(subdivisions=4, radius=10.0)
    keep = s.vertices[s.faces].mean(1)[:, 2] > -2.0
    h = trimesh.Trimesh(s.vertices * [2.5, 1.0, 1.0], s.faces[keep], process=False)
    h.remove_unreferenced_vertices()
    a = harmonic_rectangle(h.vertices, h.faces, solver="superlu")
    b = harmonic_rectangle(h.vertices, h.faces, solver="pyamg")
    assert a.solver == "superlu-colamd" and b.solver.startswith("pyamg-cg")
    # the ears below are all-boundary triangles, fixed by the boundary map: they do not
    # send the CG solution (relative residual 1e-6) to the SuperLU fallback
    assert b.solver == "pyamg-cg"
    assert np.abs(a.uv - b.uv).max() < 5e-6
    # this cut sphere has boundary ears (triangles with 3 boundary vertices on one
    # side), which collapse; nothing else may
    assert a.flipped == b.flipped == a.same_side_chords
    assert (signed_areas(a.uv, h.faces) >= -1e-15).all()


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 10_000),
    amp=st.floats(0.0, 6.0),
    freq=st.floats(0.05, 0.6),
    n=st.integers(300, 3000),
)
def test_random_bumpy_surfaces_never_flip(seed: int, amp: float, freq: float, n: int) -> None:
    rng = np.random.default_rng(seed)
    xy = rng.uniform([0, 0], [40, 10], (n, 2))
    xy = np.vstack([xy, [[0, 0], [40, 0], [40, 10], [0, 10]]])
    f = Delaunay(xy).simplices
    z = amp * np.sin(freq * xy[:, 0] * 3) * np.cos(freq * xy[:, 1] * 5) + amp * rng.normal(
        0, 0.05, len(xy)
    )
    v = np.c_[xy, z]
    p = harmonic_rectangle(v, f)
    # ears (a face with all three vertices on one rectangle side) are the only
    # allowed degeneracy and Delaunay of random points can make them
    assert p.flipped <= p.same_side_chords
    s = signed_areas(p.uv, f)
    assert (s >= -1e-15).all()  # nothing folds over


def test_count_flipped_detects_a_fold() -> None:
    v, f = _grid(5, 5, 4.0, 4.0)
    uv = v[:, :2].copy()
    assert count_flipped(uv, f) == 0
    uv[12] = [3.9, 3.9]  # drag the centre vertex across its neighbours
    assert count_flipped(uv, f) > 0
    assert count_flipped(uv, f[:, ::-1]) > 0  # relative to the majority orientation


def test_boundary_loop_order_and_errors() -> None:
    v, f = _grid(4, 3, 3.0, 2.0)
    loop = boundary_loop(f, len(v))
    assert len(loop) == 10
    nxt = {int(a): int(b) for a, b in zip(loop, np.roll(loop, -1), strict=True)}
    he = {(int(a), int(b)) for a, b in f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)}
    assert all((a, b) in he for a, b in nxt.items())  # follows the face winding
    s = trimesh.creation.icosphere(subdivisions=1)
    with pytest.raises(NotAJawError):
        harmonic_rectangle(s.vertices, s.faces)
    ann = trimesh.creation.annulus(r_min=1, r_max=2, height=0.1)
    with pytest.raises(NotAJawError):
        boundary_loop(ann.faces, len(ann.vertices))
