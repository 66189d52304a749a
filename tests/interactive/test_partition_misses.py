"""Issue 17 (the misses): the snap's inward reach, the one-pass superlevel components, the pick."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tests.meshes import grid_faces
from toothseg.eval.click_simulation import simulated_clicks
from toothseg.eval.synthetic import make_jaw
from toothseg.geometry.topology import dual_graph, edge_topology
from toothseg.interactive.checks import predicted_iou, rank_features
from toothseg.interactive.constraints import click_frame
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
    phi = (
        np.exp(-(np.linalg.norm(v[:, :2] - [-4.0, 0.0], axis=1) ** 2) / 8)
        + 0.8 * np.exp(-(np.linalg.norm(v[:, :2] - [4.0, 1.0], axis=1) ** 2) / 8)
        + 0.1 * rng.random(len(v))
    )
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
    lm = local_mesh(
        f,
        edge_topology(f, len(v)).edges,
        region,
        np.ones(len(v), bool),
        np.zeros(len(v), bool),
        len(v),
    )
    graph = dual_graph(v, lm.tri)
    out = _snap_faces(crease, lm, v, member, 3.0, graph, inward_mm=inward) > 0
    fr = np.linalg.norm(v[lm.tri].mean(axis=1)[:, :2], axis=1)
    before = member[lm.tri].sum(axis=1) >= 2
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
    wide = partition_tooth(
        ctx, pts, params=dataclasses.replace(PartitionParams(), rank=False, vote_slack=100.0)
    )
    cands = wide.work_field["candidates"]
    passing = [c for c in cands if not c[4]]
    assert passing
    got = wide.work_member[wide.work_field["ids"]]
    area = max(c[3].area_mm2 for c in passing)
    assert any(np.array_equal(got, c[2]) and c[3].area_mm2 == area for c in passing)
    best = partition_tooth(
        ctx, pts, params=dataclasses.replace(PartitionParams(), rank=False, vote_slack=0.0)
    )
    got = best.work_member[best.work_field["ids"]]
    top = max(c[1] for c in passing)
    assert any(np.array_equal(got, c[2]) and c[1] == top for c in passing)


def test_rank_features_are_the_documented_columns() -> None:
    x = rank_features(
        np.array([1.2, 0.5]),
        np.array([0.3, 0.9]),
        np.array([1, 3]),
        np.array([1.1, 0.4]),
        np.array([0.2, np.inf]),
        np.array([16.0, 80.0]),
        np.array([7.0, 30.0]),
        np.array([0.05, np.inf]),
        np.array([6.0, 6.0]),
    )
    np.testing.assert_allclose(x[0], [1, 1.2, 0.3, 0.1, 0.2, 0.8, 0.7, 0.05, 0, 0, 0.6, 0.48, 0.42])
    # clipped: rim at 5 mm, area at 40 / 20, depth at 15 / 10, ridge at 1; the wider snap
    np.testing.assert_allclose(x[1], [1, 0.5, 0.9, 0.6, 5.0, 2.0, 1.5, 1.0, 0, 1, 0.6, 1.2, 0.9])


def test_rank_returns_the_best_predicted_candidate_and_predicts_a_whole_tooth_above_its_top() -> (
    None
):
    jaw = make_jaw("lower", n_faces=20000, seed=5)
    ctx = prepare_partition(jaw.mesh, jaw="lower")
    pts = simulated_clicks(jaw.mesh.vertices, jaw.mesh.faces, jaw.labels, 36)
    part = partition_tooth(ctx, pts)
    span = 2.0 * click_frame(ctx, pts).r
    cands = part.work_field["candidates"]
    score = [predicted_iou(c[3], c[1], c[0], c[5], span) for c in cands]
    got = part.work_member[part.work_field["ids"]]
    assert any(
        np.array_equal(got, c[2]) and s == max(score) for c, s in zip(cands, score, strict=True)
    )
    tv = jaw.labels == 36
    pv = np.zeros(len(tv), bool)
    pv[part.vertices] = True
    assert (pv & tv).sum() / (pv | tv).sum() > 0.8
    # the whole crown scores above its cusp tips alone
    whole = max(cands, key=lambda c: c[3].area_mm2)[3]
    tips = dataclasses.replace(whole, extent=0.3, rim=3.0, area=1.0, depth=1.0)
    assert predicted_iou(whole, 1.0, 0.3, 1, span) > predicted_iou(tips, 1.0, 0.3, 1, span) + 0.2


def test_fine_scans_are_not_ranked() -> None:
    """The ranking weights were fitted on 0.8 mm edges: where the field runs on voxel
    clusters (a finer scan) the limits decide, exactly as with ``rank=False``."""
    jaw = make_jaw("lower", n_faces=120000, seed=5)
    ctx = prepare_partition(jaw.mesh, jaw="lower")
    assert ctx.median_edge < 0.6 * PartitionParams().coarse_mm
    pts = simulated_clicks(jaw.mesh.vertices, jaw.mesh.faces, jaw.labels, 44)
    a = partition_tooth(ctx, pts)
    b = partition_tooth(ctx, pts, params=dataclasses.replace(PartitionParams(), rank=False))
    np.testing.assert_array_equal(a.vertices, b.vertices)
    tv = jaw.labels == 44
    pv = np.zeros(len(tv), bool)
    pv[a.vertices] = True
    assert (pv & tv).sum() / (pv | tv).sum() > 0.8
