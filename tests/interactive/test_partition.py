"""The interactive partition library (issue 5): field, constraints, loops, cut, errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.meshes import grid_faces
from toothseg.errors import ClickError, ToothSegError
from toothseg.eval.click_simulation import arch_neighbours, simulated_clicks
from toothseg.eval.synthetic import make_jaw
from toothseg.interactive.field import (
    cluster_mesh,
    concave_vertices,
    damped_laplacian,
    solve_local_field,
)
from toothseg.interactive.lingual import planar_nurbs
from toothseg.interactive.partition import (
    PartitionContext,
    merge_labels,
    partition_tooth,
    prepare_partition,
)


def _groove(n: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """A V-groove along y: z = |x - 0.5| on the unit square (normals up: +z)."""
    x, y = np.meshgrid(np.linspace(0, 1, n + 1), np.linspace(0, 1, n + 1), indexing="ij")
    v = np.stack([x.ravel(), y.ravel(), np.abs(x.ravel() - 0.5)], axis=1)
    return v, grid_faces(n, n)


def test_concave_vertices_are_the_groove_bottom() -> None:
    v, f = _groove()
    conc = concave_vertices(v, f, lam=1e-6)
    bottom = np.isclose(v[:, 0], 0.5)
    interior = (v[:, 0] > 0) & (v[:, 0] < 1) & (v[:, 1] > 0) & (v[:, 1] < 1)
    assert conc[bottom & interior].all()
    # the flanks are planar: their neighbour mean lies on the plane, not above it
    flank = interior & (np.abs(v[:, 0] - 0.5) > 0.1)
    assert not conc[flank].any()


def test_damped_laplacian_multiplies_concave_edges() -> None:
    v, f = _groove()
    L1, conc = damped_laplacian(v, f, f_s=1.0, f_l=1.0, lam=1e-6)
    L2, _ = damped_laplacian(v, f, f_s=0.001, f_l=1.0, lam=1e-6)
    assert np.allclose(np.asarray(L2.sum(axis=1)).ravel(), 0.0, atol=1e-12)
    i = int(np.flatnonzero(conc)[len(np.flatnonzero(conc)) // 2])
    # every edge at a concave vertex is damped by f_s
    assert np.allclose(L2[i].toarray(), 0.001 * L1[i].toarray())
    j = int(
        np.flatnonzero(
            ~conc & (v[:, 0] < 0.2) & (v[:, 0] > 0.05) & (v[:, 1] > 0.1) & (v[:, 1] < 0.9)
        )[0]
    )
    assert np.allclose(L2[j].toarray(), L1[j].toarray())
    with pytest.raises(ValueError):
        damped_laplacian(v, f, f_s=0.0)


def test_local_field_steps_across_the_damped_groove() -> None:
    """Constraints 1 left of the groove, 0 right: the damped field drops in the groove."""
    v, f = _groove(24)
    L, _ = damped_laplacian(v, f, f_s=0.001, f_l=1.0, lam=1e-6)
    region = np.arange(len(v))
    left = np.flatnonzero(np.isclose(v[:, 0], 0.0))
    right = np.flatnonzero(np.isclose(v[:, 0], 1.0))
    phi = solve_local_field(
        L,
        region,
        np.concatenate([left, right]),
        np.concatenate([np.ones(len(left)), np.zeros(len(right))]),
    )
    assert np.allclose(phi[left], 1.0, atol=1e-3) and np.allclose(phi[right], 0.0, atol=1e-3)
    xs = v[:, 0]
    # almost the whole drop happens within one cell of the groove
    assert phi[np.isclose(xs, 0.5 - 2 / 24)].mean() > 0.9
    assert phi[np.isclose(xs, 0.5 + 2 / 24)].mean() < 0.1
    Lu, _ = damped_laplacian(v, f, f_s=1.0, f_l=1.0, lam=1e-6)
    phu = solve_local_field(
        Lu,
        region,
        np.concatenate([left, right]),
        np.concatenate([np.ones(len(left)), np.zeros(len(right))]),
    )
    assert phu[np.isclose(xs, 0.5 - 2 / 24)].mean() < 0.8  # undamped: a gentle ramp
    with pytest.raises(ValueError):
        solve_local_field(L, region[:10], left, np.ones(len(left)))


def test_cluster_mesh_keeps_the_surface() -> None:
    n = 40
    x, y = np.meshgrid(np.linspace(0, 10, n + 1), np.linspace(0, 10, n + 1), indexing="ij")
    v = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    f = grid_faces(n, n)
    cluster, cv, cf = cluster_mesh(v, f, 1.0)
    assert cluster.shape == (len(v),) and cluster.max() + 1 == len(cv)
    assert len(cv) < len(v) / 10
    # every fine vertex lies within its voxel of its cluster's mean
    assert np.abs(v - cv[cluster]).max() <= 1.0
    # same winding (normals up) and about the same area
    nrm = np.cross(cv[cf[:, 1]] - cv[cf[:, 0]], cv[cf[:, 2]] - cv[cf[:, 0]])
    assert (nrm[:, 2] > 0).all()
    assert 0.8 * 100 < 0.5 * nrm[:, 2].sum() <= 100.0 + 1e-9
    with pytest.raises(ValueError):
        cluster_mesh(v, f, 0.0)


def test_concavity_threshold_is_a_length() -> None:
    v, f = _groove(20)
    dent = concave_vertices(v, f, lam=1e-6).sum()
    assert dent > 0
    # the groove bottom sits 0.025 below its neighbours' mean here: lam above that finds none
    assert concave_vertices(v, f, lam=0.05).sum() == 0


def test_planar_nurbs_passes_through_its_points_in_their_plane() -> None:
    e0, apex, e1 = np.array([0.0, 0, 0]), np.array([1.0, 1, 0.5]), np.array([2.0, 0, 1])
    c = planar_nurbs(e0, apex, e1, 21)
    assert np.allclose(c[0], e0) and np.allclose(c[-1], e1) and np.allclose(c[10], apex)
    n = np.cross(apex - e0, e1 - e0)
    assert np.allclose((c - e0) @ n, 0.0, atol=1e-12)


def test_arch_neighbours() -> None:
    assert arch_neighbours(11) == (21, 12)
    assert arch_neighbours(36) == (35, 37)
    assert arch_neighbours(41) == (31, 42)


@pytest.fixture(scope="module")
def jaw():
    return make_jaw("lower", n_faces=20000, seed=5)


@pytest.fixture(scope="module")
def ctx(jaw) -> PartitionContext:
    auto = jaw.labels  # stands in for the automatic labels (for the FDI suggestion)
    return prepare_partition(jaw.mesh, auto_labels=auto, jaw="lower")


def _iou(jaw, part, tooth: int) -> float:
    pv = np.zeros(jaw.mesh.n_vertices, bool)
    pv[part.vertices] = True
    tv = jaw.labels == tooth
    return float((pv & tv).sum() / (pv | tv).sum())


@pytest.mark.parametrize("tooth", [31, 33, 36, 44])
def test_partition_finds_synthetic_teeth(jaw, ctx, tooth: int) -> None:
    pts = simulated_clicks(jaw.mesh.vertices, jaw.mesh.faces, jaw.labels, tooth)
    assert pts is not None
    part = partition_tooth(ctx, pts)
    assert _iou(jaw, part, tooth) > 0.75
    assert part.fdi == tooth
    doc = part.to_dict()
    assert set(doc) >= {"boundary", "vertices", "fdi", "elapsed_ms"}
    assert len(doc["boundary"]) >= 8 and doc["elapsed_ms"] > 0
    # the boundary runs around the tooth: every point is near a true tooth vertex
    tv = jaw.mesh.vertices[jaw.labels == tooth]
    d = np.min(np.linalg.norm(part.boundary[:, None, :] - tv[None, :, :], axis=2), axis=1)
    assert np.median(d) < 1.0


def test_context_round_trip_gives_the_same_partition(jaw, ctx) -> None:
    pts = simulated_clicks(jaw.mesh.vertices, jaw.mesh.faces, jaw.labels, 34)
    a = partition_tooth(ctx, pts)
    again = PartitionContext.from_bytes(ctx.to_bytes())
    b = partition_tooth(again, pts)
    assert np.array_equal(a.vertices, b.vertices) and a.fdi == b.fdi
    assert np.array_equal(again.input_auto_labels(), jaw.labels)
    with pytest.raises(ToothSegError):
        PartitionContext.from_bytes(b"not a context")


def test_lingual_refinement_keeps_a_closed_tooth(jaw, ctx) -> None:
    pts = simulated_clicks(jaw.mesh.vertices, jaw.mesh.faces, jaw.labels, 36)
    part = partition_tooth(ctx, pts, refine_lingual=True)
    assert _iou(jaw, part, 36) > 0.8
    assert len(part.boundary) >= 8


def test_bad_clicks(jaw, ctx) -> None:
    v = jaw.mesh.vertices
    pts = simulated_clicks(v, jaw.mesh.faces, jaw.labels, 35)
    with pytest.raises(ClickError, match="off the mesh"):
        partition_tooth(ctx, [pts[0], pts[1] + 5.0 * jaw.occlusal])
    far = simulated_clicks(v, jaw.mesh.faces, jaw.labels, 31)
    with pytest.raises(ClickError, match="further"):
        partition_tooth(ctx, [pts[0], far[0]])
    with pytest.raises(ClickError, match="closer"):
        partition_tooth(ctx, [pts[0], pts[0]])
    # across the arch: a buccal and a lingual point of the same tooth
    tv = np.flatnonzero(jaw.labels == 35)
    c = v[tv].mean(axis=0)
    side = np.cross(jaw.occlusal, pts[1] - pts[0])
    side /= np.linalg.norm(side)
    buccal = v[tv[np.argmax((v[tv] - c) @ side)]]
    lingual = v[tv[np.argmin((v[tv] - c) @ side)]]
    with pytest.raises(ClickError, match="same side"):
        partition_tooth(ctx, [buccal, lingual])
    with pytest.raises(ClickError):
        partition_tooth(ctx, [[0, 0, 0]])
    with pytest.raises(ClickError):
        partition_tooth(ctx, [[np.nan, 0, 0], [0, 0, 0]])


def test_third_click_steers_and_is_checked(jaw, ctx) -> None:
    """An inside click is held on the tooth, an outside one off it (issue 17); both are checked
    like the two.
    """
    v = jaw.mesh.vertices
    pts = simulated_clicks(v, jaw.mesh.faces, jaw.labels, 44)
    tv = np.flatnonzero(jaw.labels == 44)
    top = int(tv[np.argmax(v[tv] @ np.asarray(jaw.occlusal))])
    part = partition_tooth(ctx, pts, inside=v[top])
    assert top in set(part.vertices.tolist()) and _iou(jaw, part, 44) > 0.75
    assert "inside" not in part.checks_failed
    nb = np.flatnonzero(jaw.labels == 43)
    far = int(nb[np.argmax(v[nb] @ np.asarray(jaw.occlusal))])
    part = partition_tooth(ctx, pts, outside=v[far])
    assert far not in set(part.vertices.tolist()) and _iou(jaw, part, 44) > 0.75
    doc = part.to_dict()
    assert 0.0 <= doc["confidence"] <= 1.0 and doc["checks_failed"] == part.checks_failed
    with pytest.raises(ClickError, match="inside.*off the mesh"):
        partition_tooth(ctx, pts, inside=v[top] + 5.0 * np.asarray(jaw.occlusal))
    with pytest.raises(ClickError, match="inside"):
        partition_tooth(ctx, pts, inside=[1.0, 2.0])
    other = np.flatnonzero(jaw.labels == 34)
    with pytest.raises(ClickError, match="beyond the tooth"):
        partition_tooth(ctx, pts, inside=v[other[0]])


def test_checks_flag_a_wrong_region() -> None:
    """The checks judge the measurements: a region twice the click distance long, a click
    off its rim, too little area or depth, a ridge crossed, disagreement with the automatic
    tooth.
    """
    from toothseg.interactive.checks import (
        LIMITS,
        CandidateFeatures,
        check_candidate,
        confidence_of,
    )

    good = CandidateFeatures(
        extent=1.05, rim=0.2, area=20.0, area_mm2=100.0, depth=7.5, ridge=0.02, auto=0.9
    )
    assert check_candidate(good) == [] and confidence_of(good, []) > 0.5
    bad = {
        "extent": {"extent": 2.0},
        "rim": {"rim": 3.5},
        "area": {"area": 4.0},
        "depth": {"depth": 1.0},
        "ridge": {"ridge": 1.5},
        "auto": {"auto": 0.2},
        "inside": {"inside_ok": False},
        "outside": {"outside_ok": False},
    }
    import dataclasses

    for name, change in bad.items():
        feat = dataclasses.replace(good, **change)
        assert check_candidate(feat) == [name], name
        assert confidence_of(feat, [name]) <= 0.5
    assert set(LIMITS) == {"extent", "rim", "area", "depth", "ridge", "auto"}


def test_checks_pass_the_synthetic_teeth(jaw, ctx) -> None:
    """Well-clicked synthetic teeth pass every check with the automatic labels agreeing."""
    for tooth in (33, 36, 42):
        part = partition_tooth(
            ctx, simulated_clicks(jaw.mesh.vertices, jaw.mesh.faces, jaw.labels, tooth)
        )
        assert part.checks_failed == [], (tooth, part.checks_failed)
        assert part.confidence > 0.5


def test_merge_labels() -> None:
    base = np.array([0, 11, 11, 12, 12, 0])
    out = merge_labels(6, [(12, [0, 1])], base=base)
    assert out.tolist() == [12, 12, 11, 0, 0, 0]
    with pytest.raises(ToothSegError, match="overlap"):
        merge_labels(6, [(12, [0, 1]), (13, [1, 2])])
    with pytest.raises(ToothSegError, match="FDI"):
        merge_labels(6, [(19, [0])])
    with pytest.raises(ToothSegError, match="twice"):
        merge_labels(6, [(12, [0]), (12, [1])])
    with pytest.raises(ToothSegError, match="vertex ids"):
        merge_labels(6, [(12, [6])])


def test_partition_on_a_real_scan(iosseg_dir) -> None:
    from toothseg.io.mesh_io import load_mesh

    mesh = load_mesh(iosseg_dir / "007_L.ply")
    lab = np.asarray(json.loads((iosseg_dir / "007_L.json").read_text())["labels"])
    ctx = prepare_partition(mesh)
    good = 0
    for tooth in (34, 36, 44):
        part = partition_tooth(ctx, simulated_clicks(mesh.vertices, mesh.faces, lab, tooth))
        pv = np.zeros(len(lab), bool)
        pv[part.vertices] = True
        good += (pv & (lab == tooth)).sum() / (pv | (lab == tooth)).sum() > 0.9
    assert good >= 2


def test_plate_is_refused_before_any_partition() -> None:
    """A flat plate has no tooth: the context refuses it up front as not a jaw (it has no
    cusps and grooves), so no click is ever asked to find a loop on it."""
    n = 30
    x, y = np.meshgrid(np.linspace(0, 30, n + 1), np.linspace(0, 30, n + 1), indexing="ij")
    z = 0.02 * np.sin(x) * np.cos(y)
    v = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    f = grid_faces(n, n)
    from toothseg.errors import NotAJawError
    from toothseg.types import Mesh

    with pytest.raises(NotAJawError, match="cusps and concave grooves"):
        prepare_partition(Mesh(v, f))
