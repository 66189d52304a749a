"""Tests of the synthetic jaw generator (toothseg.eval.synthetic)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.sparse as sp
import trimesh
from scipy.sparse.csgraph import connected_components

from toothseg.errors import ToothSegError
from toothseg.eval.synthetic import SyntheticJaw, make_jaw, to_teeth3ds, vertex_labels_from_faces


def _cot_mean_curvature(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Signed mean curvature per vertex from the cotangent Laplacian (positive on convex bumps)."""
    n = len(v)
    L = sp.csr_matrix((n, n))
    rows, cols, vals = [], [], []
    for k in range(3):
        i, j, o = f[:, k], f[:, (k + 1) % 3], f[:, (k + 2) % 3]
        e1 = v[i] - v[o]
        e2 = v[j] - v[o]
        cot = np.einsum("ij,ij->i", e1, e2) / np.maximum(
            np.linalg.norm(np.cross(e1, e2), axis=1), 1e-12
        )
        rows += [i, j]
        cols += [j, i]
        vals += [0.5 * cot, 0.5 * cot]
    W = sp.coo_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
    ).tocsr()
    L = W - sp.diags(np.asarray(W.sum(axis=1)).ravel())
    area = np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1) / 2
    mass = np.bincount(f.ravel(), np.repeat(area / 3, 3), minlength=n)
    lap = (L @ v) / mass[:, None]  # = -2 H n  (Laplace-Beltrami of the position)
    normals = trimesh.Trimesh(v, f, process=False).vertex_normals
    return -0.5 * np.einsum("ij,ij->i", lap, normals)


def _boundary_loops(f: np.ndarray) -> int:
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    uniq, counts = np.unique(edges, axis=0, return_counts=True)
    assert counts.max() <= 2, "non-manifold edge"
    bnd = uniq[counts == 1]
    verts = np.unique(bnd)
    idx = np.searchsorted(verts, bnd)
    g = sp.coo_matrix((np.ones(len(bnd)), (idx[:, 0], idx[:, 1])), shape=(len(verts),) * 2)
    ncomp, _ = connected_components(g, directed=False)
    # every boundary vertex has exactly two boundary edges -> loops are simple
    deg = np.bincount(idx.ravel(), minlength=len(verts))
    assert np.all(deg == 2)
    return int(ncomp)


def _face_components(f: np.ndarray, mask: np.ndarray) -> int:
    """Number of edge-connected components of the faces selected by ``mask``."""
    sub = f[mask]
    if len(sub) == 0:
        return 0
    adj = trimesh.graph.face_adjacency(sub)
    g = sp.coo_matrix((np.ones(len(adj)), (adj[:, 0], adj[:, 1])), shape=(len(sub),) * 2)
    return int(connected_components(g, directed=False)[0])


@pytest.fixture(scope="module", params=["lower", "upper"])
def jaw(request: pytest.FixtureRequest) -> SyntheticJaw:
    return make_jaw(request.param, n_faces=30000, seed=3, crowding=0.6, missing=(), rotate=False)


def test_topology_is_a_disk(jaw: SyntheticJaw) -> None:
    f = jaw.mesh.faces
    v = jaw.mesh.vertices
    tm = trimesh.Trimesh(v, f, process=False)
    assert tm.euler_number == 1
    assert _face_components(f, np.ones(len(f), bool)) == 1
    assert _boundary_loops(f) == 1
    assert np.isfinite(v).all()
    assert f.dtype == np.int64 and v.dtype == np.float64
    # consistent winding: every interior edge is used once in each direction
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    assert len(np.unique(directed, axis=0)) == len(directed)


def test_size_is_jaw_like(jaw: SyntheticJaw) -> None:
    ext = np.ptp(jaw.mesh.vertices, axis=0)
    assert 55 < ext[0] < 85  # width
    assert 40 < ext[1] < 70  # depth
    assert 15 < ext[2] < 35  # height
    # crowns stick out along the occlusal direction, boundary is at the base
    v = jaw.mesh.vertices
    h = v @ jaw.occlusal
    tooth = jaw.labels > 0
    assert np.median(h[tooth]) > np.percentile(h[~tooth], 60)


@pytest.mark.parametrize("n", [10000, 50000, 200000])
def test_face_count(n: int) -> None:
    j = make_jaw("lower", n_faces=n, seed=0)
    assert abs(j.mesh.n_faces - n) <= 0.02 * n


def test_labels_valid_fdi(jaw: SyntheticJaw) -> None:
    quads = (1, 2) if jaw.jaw == "upper" else (3, 4)
    expected = {10 * q + p for q in quads for p in range(1, 8)}
    assert set(np.unique(jaw.face_labels)) == expected | {0}
    assert set(np.unique(jaw.labels)) == expected | {0}
    assert jaw.labels.dtype == np.int32 and jaw.face_labels.dtype == np.int32
    assert jaw.labels.shape == (jaw.mesh.n_vertices,)
    assert jaw.face_labels.shape == (jaw.mesh.n_faces,)
    # instances: 1..k ordered by FDI
    fdis = sorted(expected)
    for i, fdi in enumerate(fdis, start=1):
        assert np.array_equal(jaw.instances == i, jaw.labels == fdi)
    assert np.array_equal(jaw.instances == 0, jaw.labels == 0)


def test_each_tooth_is_one_patch(jaw: SyntheticJaw) -> None:
    for fdi in jaw.teeth:
        assert _face_components(jaw.mesh.faces, jaw.face_labels == fdi) == 1, fdi
    # the gum is also a single patch (it surrounds every crown)
    assert _face_components(jaw.mesh.faces, jaw.face_labels == 0) == 1


def test_patient_right_and_anterior(jaw: SyntheticJaw) -> None:
    v = jaw.mesh.vertices
    right_q = 1 if jaw.jaw == "upper" else 4
    for fdi in jaw.teeth:
        c = v[jaw.labels == fdi].mean(axis=0)
        side = (c - v.mean(axis=0)) @ jaw.right
        assert (side > 0) == (fdi // 10 == right_q), fdi
    centre = v.mean(axis=0)
    front = [(v[jaw.labels == f].mean(0) - centre) @ jaw.anterior for f in jaw.teeth if f % 10 == 1]
    back = [(v[jaw.labels == f].mean(0) - centre) @ jaw.anterior for f in jaw.teeth if f % 10 == 7]
    assert min(front) > max(back) + 20


def test_incisors_thinner_than_molars(jaw: SyntheticJaw) -> None:
    v = jaw.mesh.vertices
    tm = trimesh.Trimesh(v, jaw.mesh.faces, process=False)
    area = tm.area_faces
    q = 1 if jaw.jaw == "upper" else 4
    a1 = area[jaw.face_labels == 10 * q + 1].sum()
    a6 = area[jaw.face_labels == 10 * q + 6].sum()
    assert a6 > 1.3 * a1


def test_missing_teeth_absent() -> None:
    j = make_jaw("lower", n_faces=20000, seed=1, missing=(36, 42, 45))
    assert not set(j.teeth) & {36, 42, 45}
    assert len(j.teeth) == 11
    assert not np.isin(j.labels, [36, 42, 45]).any()
    tm = trimesh.Trimesh(j.mesh.vertices, j.mesh.faces, process=False)
    assert tm.euler_number == 1
    # the neighbours stay where they were: gap of about one molar width between 35 and 37
    full = make_jaw("lower", n_faces=20000, seed=1)
    c = {f: full.mesh.vertices[full.labels == f].mean(0) for f in (35, 37)}
    assert np.linalg.norm(c[35] - c[37]) > 14


def test_third_molars() -> None:
    j = make_jaw("upper", n_faces=20000, seed=2, third_molars=True)
    assert {18, 28} <= set(j.teeth)
    assert len(j.teeth) == 16
    with pytest.raises(ToothSegError):
        make_jaw("upper", n_faces=20000, missing=(18,))


def test_concave_at_tooth_boundaries() -> None:
    j = make_jaw("lower", n_faces=60000, seed=5, crowding=0.3, rotate=True)
    v, f = j.mesh.vertices, j.mesh.faces
    H = _cot_mean_curvature(v, f)
    fl = j.face_labels
    # vertices touching faces of two different labels: tooth/gum and tooth/tooth junctions
    lo = np.full(len(v), 10**6)
    hi = np.full(len(v), -1)
    np.minimum.at(lo, f.ravel(), np.repeat(fl, 3))
    np.maximum.at(hi, f.ravel(), np.repeat(fl, 3))
    junction = lo != hi
    tooth_tooth = junction & (lo > 0)
    tooth_gum = junction & (lo == 0)
    interior = ~junction & (lo > 0)
    assert tooth_gum.sum() > 500 and tooth_tooth.sum() > 50
    assert np.mean(H[tooth_gum]) < -0.2
    assert np.mean(H[tooth_tooth]) < -0.2
    # crown interiors are convex on average
    assert np.mean(H[interior]) > 0.05


def test_reproducible_with_seed() -> None:
    a = make_jaw("upper", n_faces=15000, seed=7, crowding=1.0, rotate=True)
    b = make_jaw("upper", n_faces=15000, seed=7, crowding=1.0, rotate=True)
    c = make_jaw("upper", n_faces=15000, seed=8, crowding=1.0, rotate=True)
    assert np.array_equal(a.mesh.vertices, b.mesh.vertices)
    assert np.array_equal(a.face_labels, b.face_labels)
    assert np.array_equal(a.pose, b.pose)
    assert not np.allclose(a.mesh.vertices, c.mesh.vertices)


def test_pose_is_rigid() -> None:
    base = make_jaw("lower", n_faces=15000, seed=4, rotate=False)
    posed = make_jaw("lower", n_faces=15000, seed=4, rotate=True)
    R, t = posed.pose[:3, :3], posed.pose[:3, 3]
    assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(base.mesh.vertices @ R.T + t, posed.mesh.vertices)
    assert np.array_equal(base.face_labels, posed.face_labels)
    assert np.array_equal(base.mesh.faces, posed.mesh.faces)
    # an explicit pose
    rot = trimesh.transformations.rotation_matrix(0.7, [1, 2, 3])[:3, :3]
    given = make_jaw("lower", n_faces=15000, seed=4, rotate=(rot, np.array([1.0, 2.0, 3.0])))
    assert np.allclose(base.mesh.vertices @ rot.T + [1, 2, 3], given.mesh.vertices)
    assert np.allclose(given.occlusal, rot @ [0, 0, 1])
    with pytest.raises(ToothSegError):
        make_jaw("lower", n_faces=15000, rotate=np.diag([1.0, 1.0, -1.0]))


def test_bad_arguments() -> None:
    with pytest.raises(ToothSegError):
        make_jaw("middle")
    with pytest.raises(ToothSegError):
        make_jaw("lower", n_faces=10)
    with pytest.raises(ToothSegError):
        make_jaw("lower", missing=(11,))


def test_vertex_labels_majority_tooth_wins_ties() -> None:
    faces = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 1]])
    fl = np.array([0, 0, 31, 31])
    out = vertex_labels_from_faces(faces, fl, 6)
    assert out.tolist() == [31, 31, 0, 31, 31, 0]


def test_teeth3ds_document() -> None:
    j = make_jaw("lower", n_faces=10000, seed=0, missing=(41,))
    doc = to_teeth3ds(j)
    text = json.dumps(doc)
    back = json.loads(text)
    assert back["jaw"] == "lower" and back["id_patient"] == "synthetic"
    assert back["labels"] == j.labels.tolist()
    assert back["instances"] == j.instances.tolist()
    assert back["face_labels"] == j.face_labels.tolist()
    assert len(back["labels"]) == j.mesh.n_vertices
