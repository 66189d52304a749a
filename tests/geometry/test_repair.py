"""Topological repair into a disk, label propagation and face labels."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from toothseg.errors import InvalidMeshError
from toothseg.geometry.labels import face_labels_from_vertex_labels as face_labels_from_vertices
from toothseg.geometry.labels import propagate_labels
from toothseg.geometry.repair import repair_edges, repair_topology, topology_summary
from toothseg.geometry.validate import validate_scan
from toothseg.io.mesh_io import load_mesh
from toothseg.types import Mesh, WorkMesh

DISK = {
    "components": 1,
    "non_manifold_edges": 0,
    "non_manifold_vertices": 0,
    "boundary_loops": 1,
    "euler": 1,
}


def bumpy_grid(nx=100, ny=60, size=(80.0, 50.0), n_bumps=14, seed=0, origin=(0.0, 0.0, 0.0)):
    """Height field on a regular grid with gaussian bumps (a jaw-like open disk).

    Returns vertices (nx*ny, 3) float64 and faces (2(nx-1)(ny-1), 3) int64,
    vertex ``ix * ny + iy``; faces are oriented with +z normals.
    """
    x = np.linspace(0, size[0], nx)
    y = np.linspace(0, size[1], ny)
    X, Y = np.meshgrid(x, y, indexing="ij")
    Z = np.zeros_like(X)
    rng = np.random.default_rng(seed)
    for _ in range(n_bumps):
        cx, cy = rng.uniform(0.1, 0.9) * size[0], rng.uniform(0.1, 0.9) * size[1]
        Z += 6.0 * np.exp(-((X - cx) ** 2 + (Y - cy) ** 2) / (2 * 3.0**2))
    v = np.c_[X.ravel(), Y.ravel(), Z.ravel()] + np.asarray(origin)
    i = (np.arange(nx - 1)[:, None] * ny + np.arange(ny - 1)[None, :]).ravel()
    f = np.r_[np.c_[i, i + ny, i + 1], np.c_[i + 1, i + ny, i + ny + 1]]
    return v, f.astype(np.int64)


def _cells(nx, ny, ix0, iy0, k):
    """Face indices of the k x k cell block at (ix0, iy0) of bumpy_grid's layout."""
    c = ((np.arange(ix0, ix0 + k)[:, None]) * (ny - 1) + np.arange(iy0, iy0 + k)[None, :]).ravel()
    n_cells = (nx - 1) * (ny - 1)
    return np.r_[c, c + n_cells]


def _loop(faces, region_vertices):
    """Boundary loop (ordered along its half-edges) of the hole around region_vertices."""
    he = np.r_[faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]
    key = {tuple(h) for h in he.tolist()}
    bnd = [tuple(h) for h in he.tolist() if (h[1], h[0]) not in key]
    sel = {u: v for u, v in bnd if u in region_vertices}
    start = next(iter(sel))
    out, cur = [start], sel[start]
    while cur != start:
        out.append(cur)
        cur = sel[cur]
    return np.array(out)


def _with_handle():
    """Grid with two square holes joined by a tube: genus 1, one boundary loop."""
    nx, ny = 60, 40
    v, f = bumpy_grid(nx, ny, n_bumps=6)
    holes = [(10, 15, 4), (40, 15, 4)]
    drop = np.concatenate([_cells(nx, ny, *h) for h in holes])
    keep = np.ones(len(f), bool)
    keep[drop] = False
    f = f[keep]
    loops = []
    for ix0, iy0, k in holes:
        ring = {ix * ny + iy for ix in range(ix0, ix0 + k + 1) for iy in range(iy0, iy0 + k + 1)}
        loops.append(_loop(f, ring))
    a, b = loops
    assert len(a) == len(b) == 16
    b = b[::-1]
    # tube faces: quad (a[i+1], a[i], b[i], b[i+1]) split in two
    n = len(a)
    i = np.arange(n)
    j = (i + 1) % n
    tube = np.r_[np.c_[a[j], a[i], b[i]], np.c_[a[j], b[i], b[j]]]
    # lift the tube's look-alike: no new vertices needed for topology
    return v, np.r_[f, tube]


def test_summary_of_analytic_shapes():
    v, f = bumpy_grid(20, 10, n_bumps=0)
    assert {k: topology_summary(v, f)[k] for k in DISK} == DISK
    s = trimesh.creation.icosphere(3)
    st = topology_summary(s.vertices, s.faces)
    assert st["boundary_loops"] == 0 and st["euler"] == 2 and st["components"] == 1
    v, f = _with_handle()
    st = topology_summary(v, f)
    assert st["euler"] == -1 and st["boundary_loops"] == 1 and st["non_manifold_edges"] == 0


def test_clean_disk_needs_no_repair():
    v, f = bumpy_grid()
    m = Mesh(v, f)
    w = repair_topology(m)
    assert w.repairs == []
    np.testing.assert_array_equal(w.vertex_map, np.arange(len(v)))
    np.testing.assert_array_equal(w.face_map, np.arange(len(f)))
    np.testing.assert_array_equal(w.faces, f)


def _check_maps(m: Mesh, w: WorkMesh):
    assert {k: topology_summary(w.vertices, w.faces)[k] for k in DISK} == DISK
    ok = w.vertex_map >= 0
    np.testing.assert_array_equal(w.vertices[ok], m.vertices[w.vertex_map[ok]])
    fo = w.face_map >= 0
    orig = m.faces[w.face_map[fo]]
    # kept faces have the same corner positions as their original face
    np.testing.assert_array_equal(w.vertices[w.faces[fo]], m.vertices[orig])


def test_repairs_island_hole_non_manifold_handle_bowtie():
    nx, ny = 60, 40
    v, f = _with_handle()
    nv = len(v)
    # hole: remove a 3x3 block
    hole = _cells(nx, ny, 25, 28, 3)
    keep = np.ones(len(f), bool)
    keep[hole] = False
    f = f[keep]
    # island: a small separate patch floating above
    iv, ifc = bumpy_grid(5, 5, size=(3.0, 3.0), n_bumps=0, origin=(50.0, 10.0, 20.0))
    v = np.r_[v, iv]
    f = np.r_[f, ifc + nv]
    # non-manifold edge: a small third face on interior edge (u, w)
    u, w = 5 * ny + 5, 6 * ny + 5
    v = np.r_[v, [(v[u] + v[w]) / 2 + [0, 0, 0.2]]]
    f = np.r_[f, [[u, w, len(v) - 1]]]
    # bow-tie: a small fan touching the grid's corner vertex 0 only
    v = np.r_[v, [[-1.0, -0.2, 0.0], [-0.2, -1.0, 0.0]]]
    f = np.r_[f, [[0, len(v) - 1, len(v) - 2]]]
    # degenerate and duplicate faces, an exact duplicate vertex
    f = np.r_[f, [[3, 3, 4]], f[100:101]]
    v = np.r_[v, v[7:8]]
    f = np.r_[f, [[len(v) - 1, 8, 7 + ny]]]  # uses the duplicate of vertex 7
    m = Mesh(v.copy(), f.copy())
    w = repair_topology(m)
    _check_maps(m, w)
    acts = {r.action: r.count for r in w.repairs}
    for a in [
        "fill_holes",
        "cut_handles",
        "remove_small_components",
        "remove_non_manifold_edge_faces",
        "remove_degenerate_faces",
        "remove_duplicate_faces",
        "merge_duplicate_vertices",
    ]:
        assert acts.get(a, 0) >= 1, (a, acts)
    assert acts["cut_handles"] == 1
    assert (w.face_map == -1).any() and (w.vertex_map == -1).any()
    # the input is untouched
    np.testing.assert_array_equal(m.faces, f)
    np.testing.assert_array_equal(m.vertices, v)
    assert all(isinstance(r.to_dict()["count"], int) for r in w.repairs)


def test_bowtie_vertex_is_resolved():
    v, f = bumpy_grid(20, 12, n_bumps=0)
    v2, f2 = bumpy_grid(6, 6, size=(4.0, 4.0), n_bumps=0, origin=(-4.0, -4.0, 0.0))
    # glue the small grid's last vertex onto vertex 0 of the big one
    f2 = f2 + len(v)
    f2[f2 == len(v) + 35] = 0
    m = Mesh(np.r_[v, v2], np.r_[f, f2])
    assert topology_summary(m.vertices, m.faces)["non_manifold_vertices"] == 1
    w = repair_topology(m)
    _check_maps(m, w)
    assert {r.action for r in w.repairs} >= {"remove_non_manifold_vertex_faces"}
    assert w.faces.shape[0] == len(f)


def test_shared_edge_topology_gives_the_same_result():
    v, f = _with_handle()
    clean = Mesh(*bumpy_grid())
    for m in (Mesh(v, f), clean):
        e = repair_edges(m)
        validate_scan(m, edges=e)
        a, b = repair_topology(m), repair_topology(m, edges=e)
        for x, y in [
            (a.vertices, b.vertices),
            (a.faces, b.faces),
            (a.vertex_map, b.vertex_map),
            (a.face_map, b.face_map),
        ]:
            np.testing.assert_array_equal(x, y)
        assert a.repairs == b.repairs
    # edges of another mesh are refused
    with pytest.raises(InvalidMeshError):
        repair_topology(clean, edges=repair_edges(Mesh(v, f)))
    with pytest.raises(InvalidMeshError):
        validate_scan(clean, edges=repair_edges(Mesh(clean.vertices, clean.faces[::-1].copy())))


def test_propagate_labels_islands_and_trimmed():
    v, f = bumpy_grid(40, 20, n_bumps=0)
    iv, ifc = bumpy_grid(4, 4, size=(2.0, 2.0), n_bumps=0, origin=(70.0, 25.0, 1.0))
    m = Mesh(np.r_[v, iv], np.r_[f, ifc + len(v)])
    w = repair_topology(m)
    assert {r.action for r in w.repairs} >= {"remove_small_components"}
    np.testing.assert_array_equal(w.vertex_map, np.arange(len(v)))
    work_labels = np.where(w.vertices[:, 0] > 40.0, 11, 0)
    trimmed = np.flatnonzero(v[:, 0] > 75.0)
    w.trimmed_vertices = trimmed
    lab = propagate_labels(m, w, work_labels)
    assert lab.dtype == np.int32 and lab.shape == (m.n_vertices,)
    expect = np.where(v[:, 0] > 40.0, 11, 0)
    expect[trimmed] = 0
    np.testing.assert_array_equal(lab[: len(v)], expect)
    # the island (x 70..72) is nearest to labelled tooth vertices at x <= 75
    assert (lab[len(v) :] == 11).all()


def test_propagate_labels_shape_check():
    v, f = bumpy_grid(20, 10, n_bumps=0)
    m = Mesh(v, f)
    w = repair_topology(m)
    with pytest.raises(ValueError):
        propagate_labels(m, w, np.zeros(3, int))


def test_face_labels_majority_and_tooth_wins():
    faces = np.array([[0, 1, 2], [0, 0, 0], [3, 4, 0], [1, 3, 4], [0, 1, 5], [2, 2, 1]])
    vl = np.array([0, 0, 11, 21, 22, 11])
    # [0,0,11]->0  [0,0,0]->0  [21,22,0]->21  [0,21,22]->21  [0,0,11]->0  [11,11,0]->11
    np.testing.assert_array_equal(face_labels_from_vertices(faces, vl), [0, 0, 21, 21, 0, 11])


def test_all_real_scans_validate_and_repair_to_disk(iosseg_dir):
    paths = sorted(iosseg_dir.glob("*.ply"))
    assert len(paths) == 120
    handles = 0
    for p in paths:
        m = load_mesh(p)
        validate_scan(m)
        w = repair_topology(m)
        s = topology_summary(w.vertices, w.faces)
        assert {k: s[k] for k in DISK} == DISK, p.name
        assert w.faces.shape[0] > 0.95 * m.n_faces, p.name
        lab = propagate_labels(m, w, np.ones(w.vertices.shape[0], int))
        assert (lab == 1).all()
        handles += sum(r.count for r in w.repairs if r.action == "cut_handles")
    assert handles > 0  # some real scans do have handles


@pytest.mark.parametrize("scale", [0.0, 1.0])
def test_degenerate_mesh_is_invalid_not_in_metres(scale):
    # every vertex at one point: no size at all, which is no unit mistake
    v = np.zeros((3000, 3)) + scale
    f = np.arange(3000).reshape(-1, 3)
    with pytest.raises(InvalidMeshError, match="degenerate") as exc:
        validate_scan(Mesh(v, np.tile(f, (4, 1))))
    assert "metres" not in str(exc.value)
