"""Analytic checks of the cotangent Laplacian and the signed mean curvature."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from toothseg.errors import InvalidMeshError
from toothseg.geometry.curvature import boundary_vertex_mask, cotangent_laplacian, mean_curvature


def _cylinder(r: float, n_around: int = 96, n_along: int = 60, length: float = 20.0):
    t = np.linspace(0, 2 * np.pi, n_around, endpoint=False)
    z = np.linspace(0, length, n_along)
    T, Z = np.meshgrid(t, z)
    v = np.stack([r * np.cos(T).ravel(), r * np.sin(T).ravel(), Z.ravel()], 1)
    idx = np.arange(n_along * n_around).reshape(n_along, n_around)
    a, b = idx[:-1], np.roll(idx, -1, axis=1)[:-1]
    c, d = idx[1:], np.roll(idx, -1, axis=1)[1:]
    f = np.concatenate(
        [np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)]
    )
    return v, f


@pytest.mark.parametrize("r", [0.5, 2.0, 7.0])
def test_sphere_mean_curvature_is_one_over_r(r: float) -> None:
    s = trimesh.creation.icosphere(subdivisions=5, radius=r)
    H = mean_curvature(s.vertices, s.faces)
    assert np.allclose(H, 1.0 / r, rtol=0.02)


def test_inward_normals_flip_sign() -> None:
    s = trimesh.creation.icosphere(subdivisions=4, radius=3.0)
    H = mean_curvature(s.vertices, s.faces[:, ::-1])
    assert np.allclose(H, -1.0 / 3.0, rtol=0.02)


def test_plane_is_flat_and_boundary_rule() -> None:
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 10, (2000, 2))
    from scipy.spatial import Delaunay

    f = Delaunay(xy).simplices
    v = np.c_[xy, np.zeros(len(xy))]
    H = mean_curvature(v, f)
    assert np.abs(H).max() < 1e-9
    # a tilted plane too
    R = trimesh.transformations.rotation_matrix(0.7, [1, 2, 3])[:3, :3]
    assert np.abs(mean_curvature(v @ R.T, f)).max() < 1e-9


def test_cylinder_half_curvature() -> None:
    r = 3.0
    v, f = _cylinder(r)
    H = mean_curvature(v, f)
    bnd = boundary_vertex_mask(f, len(v))
    assert bnd.sum() == 2 * 96
    # interior vertices: 1 / (2 r); boundary ones copy their interior neighbours
    assert np.allclose(H, 1.0 / (2 * r), rtol=0.02)


def test_laplacian_properties() -> None:
    s = trimesh.creation.icosphere(subdivisions=3, radius=2.0)
    L, mass = cotangent_laplacian(s.vertices, s.faces)
    assert L.shape == (len(s.vertices),) * 2
    assert abs(L - L.T).max() < 1e-12
    assert np.abs(np.asarray(L.sum(axis=1))).max() < 1e-10
    assert np.isclose(mass.sum(), s.area, rtol=1e-9)
    # positive semi-definite: x^T L x >= 0 for random x
    x = np.random.default_rng(1).normal(size=len(s.vertices))
    assert x @ (L @ x) > 0


def test_concave_dent_is_negative() -> None:
    # a plane with a smooth dent (a bowl): concave seen from the normal side
    g = np.linspace(-5, 5, 81)
    X, Y = np.meshgrid(g, g)
    Z = -2.0 * np.exp(-(X**2 + Y**2) / 2.0)
    v = np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1)
    idx = np.arange(81 * 81).reshape(81, 81)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    f = np.concatenate(
        [np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)]
    )
    H = mean_curvature(v, f)  # normals point to +z (counter-clockwise in xy)
    centre = idx[40, 40]
    assert H[centre] < -0.5  # analytic: -(d2z/dx2 + d2z/dy2)/2 * -1 = -2 at the bottom
    assert np.isclose(H[centre], -2.0, rtol=0.1)


def test_bad_input() -> None:
    with pytest.raises(InvalidMeshError):
        mean_curvature(np.zeros((3, 2)), np.array([[0, 1, 2]]))
    with pytest.raises(InvalidMeshError):
        mean_curvature(np.zeros((3, 3)), np.array([[0, 1, 5]]))
    with pytest.raises(InvalidMeshError):
        cotangent_laplacian(np.full((3, 3), np.nan), np.array([[0, 1, 2]]))


def test_edge_topology_matches_a_unique_reference() -> None:
    from toothseg.geometry.topology import edge_topology

    s = trimesh.creation.icosphere(subdivisions=3)
    rng = np.random.default_rng(0)
    f = s.faces[rng.random(len(s.faces)) < 0.7]  # holes, boundary edges, some isolated faces
    n = len(s.vertices)
    topo = edge_topology(f, n)
    he = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    uniq, inv, cnt = np.unique(he[:, 0] * n + he[:, 1], return_inverse=True, return_counts=True)
    assert np.array_equal(topo.edges, np.stack([uniq // n, uniq % n], 1))
    assert np.array_equal(topo.he_edge, inv.ravel()) and np.array_equal(topo.count, cnt)
    assert np.array_equal(topo.boundary_vertices(n), boundary_vertex_mask(f, n))
    fa, fb, e = topo.face_pairs()
    assert (topo.count[e] == 2).all() and len(e) == (cnt == 2).sum()
    # the two faces really share that edge
    for a, b, k in zip(fa[:50], fb[:50], e[:50], strict=True):
        assert set(topo.edges[k]) <= set(f[a]) & set(f[b]) and a != b
