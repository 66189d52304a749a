"""Issue 17 (the misses): the snap's inward reach, the one-pass superlevel components, the pick."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tests.meshes import grid_faces
from toothseg.eval.click_simulation import simulated_clicks
from toothseg.eval.synthetic import make_jaw
from toothseg.geometry.topology import dual_graph, edge_topology
from toothseg.interactive.field import cluster_mesh
from toothseg.interactive.isoloops import local_mesh, maximin_paths
from toothseg.interactive.partition import (
    PartitionParams,
    _snap_faces,
    partition_tooth,
    prepare_partition,
)


def _plate(n: int = 60, step: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    x, y = np.meshgrid(np.arange(n + 1) * step, np.arange(n + 1) * step, indexing="ij")
    v = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    return v - v.mean(axis=0), grid_faces(n, n)


def _components_of_top(edges: np.ndarray, mask: np.ndarray, top: int) -> np.ndarray:
    """Reference: the connected component of ``top`` in ``mask`` by a plain graph search."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    keep = mask[edges[:, 0]] & mask[edges[:, 1]]
    r = len(mask)
    g = sp.coo_matrix((np.ones(int(keep.sum())), (edges[keep, 0], edges[keep, 1])), shape=(r, r))
    _, lab = connected_components(g, directed=False)
    return mask & (lab == lab[top])


def test_maximin_paths_is_every_superlevel_component_at_once() -> None:
    v, f = _plate(40)
    e = edge_topology(f, len(v)).edges
    rng = np.random.default_rng(3)
    # two bumps and noise: superlevel sets split and merge as the level falls
    phi = (np.exp(-np.linalg.norm(v[:, :2] - [-4.0, 0.0], axis=1) ** 2 / 8)
           + 0.8 * np.exp(-np.linalg.norm(v[:, :2] - [4.0, 1.0], axis=1) ** 2 / 8) + 0.1 * rng.random(len(v)))
    top = int(np.argmax(phi))
    reach = maximin_paths(e, phi, np.array([top]))
    assert reach[top] == phi[top]
    for t in np.linspace(0.05, 1.0, 20):
        if phi[top] >= t:
            np.testing.assert_array_equal(reach >= t, _components_of_top(e, phi >= t, top))
    # several sources: the union of their components
    src = np.array([top, int(np.argmin(np.linalg.norm(v[:, :2] - [4.0, 1.0], axis=1)))])
    both = maximin_paths(e, phi, src)
    t = 0.6
    ref = _components_of_top(e, phi >= t, src[0]) | _components_of_top(e, phi >= t, src[1])
    np.testing.assert_array_equal(both >= t, ref)
    # a vertex no path reaches
    e_cut = e[(e != 0).all(axis=1)]
    assert maximin_paths(e_cut, phi, np.array([top]))[0] == -np.inf


def test_cluster_mesh_numbers_voxels_in_row_order() -> None:
    jaw = make_jaw("lower", n_faces=20000, seed=2)
    v, f = jaw.mesh.vertices, jaw.mesh.faces
    cluster, _cv, cf = cluster_mesh(v, f, 0.8)
    key = np.floor((v - v.min(axis=0)) / 0.8).astype(np.int64)
    _, ref = np.unique(key, axis=0, return_inverse=True)
    np.testing.assert_array_equal(cluster, ref.ravel())
    c = cluster[f]
    c = c[(c[:, 0] != c[:, 1]) & (c[:, 1] != c[:, 2]) & (c[:, 0] != c[:, 2])]
    _, first = np.unique(np.sort(c, axis=1), axis=0, return_index=True)
    np.testing.assert_array_equal(cf, c[np.sort(first)])


@pytest.mark.parametrize("inward", [0.0, 1.0, 3.0])
def test_snap_moves_the_loop_inward_no_further_than_asked(inward: float) -> None:
    """A disc of radius 8 mm with a deep crease ring at 5.8 mm inside it, 2.2 mm in.

    With the inward reach at 3 mm the snap may jump to that ring; at 1 mm it cannot, and
    keeps every face more than ~1 mm (plus a face) inside the disc's edge.
    """
    v, f = _plate(60, 0.5)
    rad = np.linalg.norm(v[:, :2], axis=1)
    member = rad <= 8.0
    crease = np.where(np.abs(rad - 5.8) < 0.4, -5.0, 0.0)  # concave ring
    region = np.arange(len(v))
    lm = local_mesh(f, edge_topology(f, len(v)).edges, region, np.ones(len(v), bool), np.zeros(len(v), bool), len(v))
    graph = dual_graph(v, lm.tri)
    out = _snap_faces(crease, lm, v, member, 3.0, graph, inward_mm=inward) > 0
    fr = np.linalg.norm(v[lm.tri].mean(axis=1)[:, :2], axis=1)
    before = (member[lm.tri].sum(axis=1) >= 2)
    if inward == 0.0:
        assert (out | ~before).all()  # nothing of the candidate is dropped
    else:
        deep = fr < 8.0 - inward - 0.75
        assert out[deep].all()
    if inward == 3.0:
        assert not out[(fr > 6.5) & (fr < 7.5)].any()  # it did move onto the inner crease ring


def test_vote_slack_returns_the_largest_passing_candidate_near_the_best_vote() -> None:
    jaw = make_jaw("lower", n_faces=20000, seed=5)
    ctx = prepare_partition(jaw.mesh, jaw="lower")
    pts = simulated_clicks(jaw.mesh.vertices, jaw.mesh.faces, jaw.labels, 45)
    wide = partition_tooth(ctx, pts, params=dataclasses.replace(PartitionParams(), vote_slack=100.0))
    cands = wide.work_field["candidates"]
    passing = [c for c in cands if not c[4]]
    assert passing
    got = wide.work_member[wide.work_field["ids"]]
    area = max(c[3].area_mm2 for c in passing)
    assert any(np.array_equal(got, c[2]) and c[3].area_mm2 == area for c in passing)
    best = partition_tooth(ctx, pts, params=dataclasses.replace(PartitionParams(), vote_slack=0.0))
    got = best.work_member[best.work_field["ids"]]
    top = max(c[1] for c in passing)
    assert any(np.array_equal(got, c[2]) and c[1] == top for c in passing)
