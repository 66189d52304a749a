"""Surface step of paper 002 §3.1: threshold, marching cubes in mm, normals, smoothing."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from toothseg.ct import surface
from toothseg.errors import NoTeethError


def _ball(spacing, radius=3.0, rot=None):
    spacing = np.asarray(spacing, float)
    shape = tuple(int(np.ceil(8.0 / s)) for s in spacing)
    aff = np.eye(4)
    aff[:3, :3] = (np.eye(3) if rot is None else rot) @ np.diag(spacing)
    aff[:3, 3] = [5.0, -3.0, 2.0]
    ijk = np.indices(shape).reshape(3, -1).T
    centre_ijk = (np.array(shape) - 1) / 2
    r = np.linalg.norm((ijk - centre_ijk) * spacing, axis=1).reshape(shape)
    # a blurred ball: 2000 HU inside, 0 outside, edge 0.3 mm wide
    field = (2000.0 / (1.0 + np.exp((r - radius) / 0.1))).astype(np.float32)
    centre = aff[:3, :3] @ centre_ijk + aff[:3, 3]
    return field, aff, centre


@pytest.mark.parametrize("spacing", [(0.2, 0.2, 0.2), (0.25, 0.4, 0.5), (0.5, 0.3, 0.2)])
def test_marching_cubes_in_mm_across_voxel_sizes(spacing):
    field, aff, centre = _ball(spacing)
    v, f = surface.marching_cubes_mm(field, 1000.0, aff)
    r = np.linalg.norm(v - centre, axis=1)
    assert abs(r.mean() - 3.0) < 0.05
    vol = surface.signed_volume(v, f)
    assert vol == pytest.approx(4 / 3 * np.pi * 27, rel=0.03)
    chk = surface.mesh_checks(v, f)
    assert chk["watertight"] and chk["manifold"] and chk["outward"]


def test_marching_cubes_oblique_grid_and_gradient_normals():
    c, s = np.cos(0.5), np.sin(0.5)
    rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]) @ np.diag([-1.0, 1.0, 1.0])  # mirrored too
    field, aff, centre = _ball((0.3, 0.35, 0.4), rot=rot)
    v, f = surface.marching_cubes_mm(field, 1000.0, aff)
    assert abs(np.linalg.norm(v - centre, axis=1).mean() - 3.0) < 0.05
    assert surface.signed_volume(v, f) > 0
    n = surface.gradient_normals(field, v, aff)
    radial = (v - centre) / np.linalg.norm(v - centre, axis=1, keepdims=True)
    cos = np.einsum("ij,ij->i", n, radial)
    assert np.percentile(cos, 5) > 0.97  # outward, along the true normal
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-9)


def test_laplacian_shrinks_taubin_keeps_volume():
    field, aff, _ = _ball((0.25, 0.25, 0.25))
    v, f = surface.marching_cubes_mm(field, 1000.0, aff)
    v0 = surface.signed_volume(v, f)
    lap = surface.signed_volume(surface.laplacian_smooth(v, f, 20), f)
    tau = surface.signed_volume(surface.taubin_smooth(v, f, 20), f)
    assert lap < 0.97 * v0
    assert abs(tau - v0) / v0 < 0.01
    assert abs(tau - v0) < abs(lap - v0) / 3


def test_decimate_to_target_keeps_a_closed_mesh():
    field, aff, _ = _ball((0.2, 0.2, 0.2))
    v, f = surface.marching_cubes_mm(field, 1000.0, aff)
    dv, df = surface.decimate(v, f, 1000)
    assert 800 <= len(df) <= 1200 < len(f)
    chk = surface.mesh_checks(dv, df)
    assert chk["watertight"] and chk["manifold"]
    assert chk["volume_mm3"] == pytest.approx(surface.signed_volume(v, f), rel=0.03)


def test_mesh_checks_catch_open_pinched_and_inverted_meshes():
    s = trimesh.creation.icosphere(2)
    assert surface.mesh_checks(s.vertices, s.faces)["manifold"]
    assert not surface.mesh_checks(s.vertices, s.faces[1:])["watertight"]
    assert not surface.mesh_checks(s.vertices, s.faces[:, ::-1])["outward"]
    a = trimesh.creation.icosphere(1)
    top = int(np.argmax(a.vertices[:, 2]))
    b = a.vertices.copy()
    b[:, 2] = 2 * a.vertices[top, 2] - b[:, 2]
    two = surface.mesh_checks(
        np.vstack([a.vertices, b]), np.vstack([a.faces, a.faces[:, ::-1] + len(b)])
    )
    assert two["watertight"] and not two["manifold"]


def test_threshold_from_histogram_lies_between_bone_and_dentin():
    rng = np.random.default_rng(0)
    vals = np.concatenate(
        [
            rng.normal(40, 40, 400_000),
            rng.normal(700, 60, 200_000),
            rng.normal(1150, 50, 60_000),
            rng.normal(1800, 70, 40_000),
            rng.normal(2900, 80, 15_000),
        ]
    ).astype(np.float32)
    thr = surface.tooth_threshold(vals.reshape(100, -1, 1))
    assert 1250 < thr.value < 1700
    assert 1900 < thr.enamel < 2800
    with pytest.raises(NoTeethError):
        surface.tooth_threshold(rng.normal(300, 100, (50, 50, 4)).astype(np.float32))


def test_self_intersections_counts_crossing_faces():
    s = trimesh.creation.icosphere(3)
    assert surface.self_intersections(s.vertices, s.faces) == 0
    v = s.vertices.copy()
    v[int(np.argmax(v[:, 2]))] = [0.0, 0.0, -1.5]  # one vertex pushed through the far side
    assert surface.self_intersections(v, s.faces) > 0
    a, b = trimesh.creation.box(), trimesh.creation.box()
    b.apply_translation([0.5, 0.3, 0.2])
    assert (
        surface.self_intersections(
            np.vstack([a.vertices, b.vertices]), np.vstack([a.faces, b.faces + 8])
        )
        > 0
    )
    b.apply_translation([3.0, 0.0, 0.0])  # apart: none
    assert (
        surface.self_intersections(
            np.vstack([a.vertices, b.vertices]), np.vstack([a.faces, b.faces + 8])
        )
        == 0
    )


def _brute_crossings(v, f):
    """Every face pair tested by the narrow phase: the reference for the broad phase."""
    i, j = np.triu_indices(len(f), 1)
    hit = surface.crossing_pairs(v, f, np.stack([i, j], 1))
    return hit[np.lexsort((hit[:, 1], hit[:, 0]))]


def test_self_intersections_broad_phase_long_faces_and_groups():
    """Faces of very different sizes (long band faces beside fine crown faces) find the same
    crossing pairs as a test of every pair; ``groups`` leaves out pairs within a group."""
    rng = np.random.default_rng(3)
    n = 300
    c = rng.uniform(0, 5, (n, 3))
    size = np.exp(rng.normal(-1.5, 1.0, n))
    size[:10] = 4.0  # a few faces 20-50 times the median
    v = (c[:, None, :] + rng.normal(0, 1, (n, 3, 3)) * size[:, None, None]).reshape(-1, 3)
    f = np.arange(3 * n).reshape(-1, 3)
    ref = _brute_crossings(v, f)
    assert len(ref) > 20
    got = surface.self_intersections(v, f, return_pairs=True)
    assert np.array_equal(got, ref)
    groups = rng.integers(-1, 2, n)
    ga, gb = groups[ref[:, 0]], groups[ref[:, 1]]
    want = ref[(ga != gb) | (ga < 0)]
    assert np.array_equal(surface.self_intersections(v, f, return_pairs=True, groups=groups), want)
