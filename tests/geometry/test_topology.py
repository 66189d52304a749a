"""``toothseg.geometry.topology`` against trimesh, on random meshes (hypothesis) and on
closed, open, non-manifold and degenerate ones."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from toothseg.geometry.topology import (
    MeshTopology,
    corner_major,
    dual_graph,
    edge_topology,
    face_areas,
    face_normals,
    mesh_edges,
)


@st.composite
def triangle_soups(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray]:
    """Random meshes: few vertices so that edges are shared (often by 3+ faces), no
    repeated corner inside a face (trimesh drops those), coordinates in mm."""
    n = draw(st.integers(3, 12))
    m = draw(st.integers(1, 30))
    rows = draw(
        st.lists(
            st.lists(st.integers(0, n - 1), min_size=3, max_size=3, unique=True),
            min_size=m,
            max_size=m,
        )
    )
    v = draw(arrays(np.float64, (n, 3), elements=st.floats(-50, 50, allow_nan=False, width=32)))
    return v, np.asarray(rows, np.int64)


def _trimesh(v: np.ndarray, f: np.ndarray) -> trimesh.Trimesh:
    return trimesh.Trimesh(v, f, process=False, validate=False)


@settings(max_examples=100, deadline=None)
@given(triangle_soups())
def test_edges_are_trimesh_edges_unique(mesh: tuple[np.ndarray, np.ndarray]) -> None:
    v, f = mesh
    topo = MeshTopology(v, f)
    ref = np.unique(np.sort(_trimesh(v, f).edges_unique, axis=1), axis=0)
    assert np.array_equal(topo.edges, ref)
    # every half-edge maps to its own undirected edge; counts add up to 3m
    he = np.stack([f.ravel(), f[:, [1, 2, 0]].ravel()], axis=1)
    assert np.array_equal(np.sort(he, axis=1), topo.edges[topo.edge_topology.he_edge])
    assert topo.edge_count.sum() == 3 * len(f)


@settings(max_examples=100, deadline=None)
@given(triangle_soups())
def test_face_adjacency_is_trimesh_face_adjacency_on_two_face_edges(
    mesh: tuple[np.ndarray, np.ndarray],
) -> None:
    """trimesh pairs the faces of every edge with exactly two faces (it drops edges of 3+),
    as :attr:`MeshTopology.face_adjacency` does."""
    v, f = mesh
    topo = MeshTopology(v, f)
    ours = {tuple(sorted(p)) for p in topo.face_adjacency.tolist()}
    ref = {tuple(sorted(p)) for p in _trimesh(v, f).face_adjacency.tolist()}
    assert ours == ref


@settings(max_examples=100, deadline=None)
@given(triangle_soups())
def test_edge_faces_and_dual_graph_agree_with_the_incidences(
    mesh: tuple[np.ndarray, np.ndarray],
) -> None:
    v, f = mesh
    topo = MeshTopology(v, f)
    edges, ef = mesh_edges(f)
    assert np.array_equal(edges, topo.edges)
    assert np.array_equal(ef, topo.edge_faces)
    face_sets = [set(map(int, row)) for row in f]
    for (a, b), (fa, fb), c in zip(
        edges.tolist(), ef.tolist(), topo.edge_count.tolist(), strict=True
    ):
        assert {a, b} <= face_sets[fa]
        assert (fb == -1) == (c == 1)
        if fb >= 0:
            assert fb != fa and {a, b} <= face_sets[fb]
    g = dual_graph(v, f)
    assert g.fa.shape == g.fb.shape == (int((topo.edge_count >= 2).sum()),)
    # the neighbour table names each arc from both of its faces
    for arc, (x, y) in enumerate(zip(g.fa.tolist(), g.fb.tolist(), strict=True)):
        assert y in g.nbr[x].tolist() and x in g.nbr[y].tolist()
        assert arc in g.arc_of[x].tolist() and arc in g.arc_of[y].tolist()


@settings(max_examples=100, deadline=None)
@given(triangle_soups())
def test_areas_normals_and_boundary_match_trimesh(mesh: tuple[np.ndarray, np.ndarray]) -> None:
    v, f = mesh
    tm = _trimesh(v, f)
    topo = MeshTopology(v, f)
    assert np.allclose(topo.face_areas, tm.area_faces, rtol=1e-9, atol=1e-9)
    raw = face_normals(v, f, unit=False)
    assert np.allclose(np.linalg.norm(raw, axis=1), 2 * face_areas(v, f), rtol=1e-9, atol=1e-9)
    good = topo.face_areas > 1e-6
    assert np.allclose(topo.face_normals[good], tm.face_normals[good], atol=1e-6)
    border = np.zeros(len(v), bool)
    border[topo.boundary_edges.ravel()] = True
    assert np.array_equal(topo.boundary_vertices, border)


@settings(max_examples=100, deadline=None)
@given(triangle_soups(), st.data())
def test_subset_equals_a_fresh_edge_topology(
    mesh: tuple[np.ndarray, np.ndarray], data: st.DataObject
) -> None:
    """``EdgeTopology.subset`` (the repair's drop-faces-without-a-new-sort) is the topology
    computed from scratch of the faces kept."""
    v, f = mesh
    keep = np.asarray(data.draw(st.lists(st.booleans(), min_size=len(f), max_size=len(f))), bool)
    sub = edge_topology(f, len(v)).subset(keep)
    ref = edge_topology(f[keep], len(v))
    for name in ("edges", "he_edge", "count", "he_order"):
        assert np.array_equal(getattr(sub, name), getattr(ref, name)), name


@settings(max_examples=100, deadline=None)
@given(triangle_soups())
def test_half_edge_pairs_twins_and_groups_follow_the_faces(
    mesh: tuple[np.ndarray, np.ndarray],
) -> None:
    v, f = mesh
    m = len(f)
    topo = edge_topology(f, len(v))
    tails, heads = f.ravel(), f[:, [1, 2, 0]].ravel()
    undirected = np.sort(np.stack([tails, heads], axis=1), axis=1)
    # pairs: the two half-edges of each two-face edge, corner-major first
    a, b, e2 = topo.half_edge_pairs
    assert np.array_equal(e2, np.flatnonzero(topo.count == 2))
    assert np.array_equal(undirected[a], topo.edges[e2]) and np.array_equal(
        undirected[b], topo.edges[e2]
    )
    assert (a != b).all() and (corner_major(a, m) < corner_major(b, m)).all()
    # twins: opposite half-edges of oppositely oriented two-face edges, symmetric
    twin = topo.twins(f)
    has = np.flatnonzero(twin >= 0)
    assert np.array_equal(twin[twin[has]], has)
    assert np.array_equal(tails[has], heads[twin[has]]) and np.array_equal(
        heads[has], tails[twin[has]]
    )
    assert (topo.count[topo.he_edge[has]] == 2).all()
    oriented = int((tails[a] == heads[b]).sum())
    assert has.size == 2 * oriented
    # grouped: every half-edge of the chosen edges once, by edge, corner-major inside
    mask = topo.count >= 2
    he, group = topo.grouped_half_edges(mask)
    assert np.array_equal(np.sort(he), np.flatnonzero(mask[topo.he_edge]))
    assert np.array_equal(topo.he_edge[he], np.flatnonzero(mask)[group])
    same = group[1:] == group[:-1]
    assert (np.diff(group) >= 0).all() and (np.diff(corner_major(he, m))[same] > 0).all()
    # border half-edges: one per one-face edge, in edge order
    border = topo.boundary_half_edges()
    assert np.array_equal(topo.he_edge[border], np.flatnonzero(topo.count == 1))


def test_closed_sphere_has_no_border_and_every_face_three_neighbours() -> None:
    s = trimesh.creation.icosphere(subdivisions=3, radius=10.0)
    topo = MeshTopology(s.vertices, s.faces)
    assert not topo.boundary_vertices.any()
    assert (topo.edge_count == 2).all()
    assert (topo.dual_graph.nbr >= 0).all()
    assert topo.face_areas.sum() == pytest.approx(4 * np.pi * 100, rel=0.01)  # mm², r = 10 mm
    assert len(topo.edges) == len(s.edges_unique)


def test_open_strip_border_and_cached_properties() -> None:
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], float)
    f = np.array([[0, 1, 2], [1, 3, 2]])
    topo = MeshTopology(v, f)
    assert topo.boundary_vertices.all()
    assert topo.face_adjacency.tolist() == [[0, 1]]
    assert topo.edge_faces[topo.edge_count == 2].tolist() == [[0, 1]]
    assert topo.face_normals.tolist() == [[0, 0, 1], [0, 0, 1]]
    assert topo.dual_graph is topo.dual_graph  # computed once


def test_rejects_faces_of_the_wrong_shape() -> None:
    with pytest.raises(ValueError, match=r"\(m, 3\)"):
        MeshTopology(np.zeros((3, 3)), np.array([0, 1, 2]))


@pytest.mark.parametrize("r", [0.5, 10.0])
def test_sphere_vertex_normals_point_radially(r: float) -> None:
    from toothseg.geometry.topology import vertex_normals

    s = trimesh.creation.icosphere(subdivisions=3, radius=r)
    n = vertex_normals(s.vertices, s.faces)
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
    assert np.einsum("ij,ij->i", n, s.vertices / r).min() > 0.999  # outward, radial


def test_half_edges_run_around_each_face() -> None:
    from toothseg.geometry.topology import half_edges

    f = np.array([[0, 1, 2], [2, 1, 3]])
    assert half_edges(f).tolist() == [[0, 1], [1, 2], [2, 0], [2, 1], [1, 3], [3, 2]]
