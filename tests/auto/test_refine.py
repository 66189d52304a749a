"""Tests of toothseg.auto.refine on analytic surfaces."""

from __future__ import annotations

import numpy as np
import pytest
from meshes import grid_faces

from toothseg.auto.refine import refine_faces
from toothseg.eval.vertex_level import refine
from toothseg.geometry.curvature import mean_curvature
from toothseg.geometry.labels import vertex_labels_from_face_labels
from toothseg.geometry.topology import dual_graph, mesh_edges


def bump_grid(
    centres: list[tuple[float, float]], radius: float = 3.0, h: float = 0.25, size: float = 16.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Height field with paraboloid 'teeth' z = 2 (1 - (r/R)^2) that meet the flat gum
    in a concave crease at r = R.  Returns vertices, faces, true instance per vertex."""
    k = int(round(size / h))
    xs, ys = np.meshgrid(np.arange(k + 1) * h, np.arange(k + 1) * h, indexing="ij")
    x, y = xs.ravel(), ys.ravel()
    z = np.zeros_like(x)
    inst = np.zeros(x.size, np.int64)
    for i, (cx, cy) in enumerate(centres, start=1):
        r2 = ((x - cx) ** 2 + (y - cy) ** 2) / radius**2
        inside = r2 < 1.0
        z = np.where(inside, np.maximum(z, 2.0 * (1.0 - r2)), z)
        inst[inside] = i
    f = grid_faces(k, k)
    return np.stack([x, y, z], axis=1), f, inst


def shrink(
    v: np.ndarray, inst: np.ndarray, centres: list[tuple[float, float]], r: float
) -> np.ndarray:
    out = np.zeros_like(inst)
    for i, (cx, cy) in enumerate(centres, start=1):
        out[(inst == i) & (np.hypot(v[:, 0] - cx, v[:, 1] - cy) < r)] = i
    return out


def on_crease(v: np.ndarray, centres: list[tuple[float, float]], radius: float = 3.0) -> np.ndarray:
    """Vertices within one grid ring (0.3 mm) of a crease r = R: either label is right."""
    r = np.min([np.hypot(v[:, 0] - cx, v[:, 1] - cy) for cx, cy in centres], axis=0)
    return np.abs(r - radius) < 0.3


def test_curvature_cut_lands_on_the_concave_crease() -> None:
    centres = [(8.0, 8.0)]
    v, f, truth = bump_grid(centres)
    H = mean_curvature(v, f)
    pre = shrink(v, truth, centres, 1.8)
    out = refine(v, f, pre, H, capacity="curvature", band_mm=2.5)
    assert out.dtype == np.int32 and out.shape == truth.shape
    free = on_crease(v, centres)
    assert np.sum((pre != truth) & ~free) > 100
    assert np.array_equal(out[~free], truth[~free])


def test_fcc_improves_but_is_less_exact() -> None:
    centres = [(8.0, 8.0)]
    v, f, truth = bump_grid(centres)
    H = mean_curvature(v, f)
    pre = shrink(v, truth, centres, 1.8)
    out = refine(v, f, pre, H, capacity="fcc", band_mm=2.5)
    free = on_crease(v, centres)
    before = np.sum((pre != truth) & ~free)
    after = np.sum((out != truth) & ~free)
    assert after < 0.6 * before
    # paper 000's ablation: the curvature capacity is better than FCC
    cur = refine(v, f, pre, H, capacity="curvature", band_mm=2.5)
    assert np.sum((cur != truth) & ~free) < after


def test_two_touching_teeth_do_not_overlap_and_stay_connected() -> None:
    centres = [(5.0, 8.0), (10.5, 8.0)]  # crowns 0.5 mm apart
    v, f, truth = bump_grid(centres)
    H = mean_curvature(v, f)
    pre = shrink(v, truth, centres, 2.0)
    out = refine(v, f, pre, H, band_mm=3.0)
    assert set(np.unique(out).tolist()) == {0, 1, 2}
    free = on_crease(v, centres)
    assert np.array_equal(out[~free], truth[~free])
    # every tooth is one connected piece
    e, _ = mesh_edges(f)
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    for t in (1, 2):
        s = (out[e[:, 0]] == t) & (out[e[:, 1]] == t)
        g = csr_matrix((np.ones(s.sum()), (e[s, 0], e[s, 1])), shape=(len(v), len(v)))
        _, cc = connected_components(g, directed=False)
        assert len(np.unique(cc[out == t])) == 1


def test_band_rings_and_inward_band() -> None:
    centres = [(8.0, 8.0)]
    v, f, truth = bump_grid(centres)
    H = mean_curvature(v, f)
    pre = shrink(v, truth, centres, 2.0)
    free = on_crease(v, centres)
    out = refine(v, f, pre, H, band_rings=8)
    assert np.array_equal(out[~free], truth[~free])
    # a mask that spills 0.75 mm onto the gum is pulled back with an inward band
    big = shrink(v, np.ones_like(truth), centres, 3.75)
    out2 = refine(v, f, big, H, band_mm=1.0, inward_mm=2.0)
    assert np.sum((big != truth) & ~free) > 50
    assert np.array_equal(out2[~free], truth[~free])


def test_no_teeth_and_tooth_without_gum_are_unchanged() -> None:
    v, f, truth = bump_grid([(8.0, 8.0)])
    H = mean_curvature(v, f)
    zero = np.zeros_like(truth)
    assert np.array_equal(refine(v, f, zero, H), zero)
    allt = np.ones_like(truth)
    assert np.array_equal(refine(v, f, allt, H), allt)


def test_extreme_curvature_does_not_overflow() -> None:
    centres = [(8.0, 8.0)]
    v, f, truth = bump_grid(centres)
    H = mean_curvature(v, f) * 1e6
    pre = shrink(v, truth, centres, 1.8)
    out = refine(v, f, pre, H)
    free = on_crease(v, centres)
    assert np.array_equal(out[~free], truth[~free])


def test_bad_inputs_raise() -> None:
    v, f, truth = bump_grid([(8.0, 8.0)], size=4.0)
    H = np.zeros(len(v))
    with pytest.raises(ValueError):
        refine(v, f, truth, H, capacity="bogus")
    with pytest.raises(ValueError):
        refine(v, f, truth[:-1], H)
    with pytest.raises(ValueError):
        refine(v, f, truth, H[:-1])
    with pytest.raises(ValueError):
        refine(v, f, truth, H, band_mm=-1.0)
    with pytest.raises(ValueError):
        refine(v, f, -truth - 1, H)
    with pytest.raises(ValueError):
        refine(v, f, truth, np.full(len(v), np.nan))


# --------------------------------------------------------------------------- face level


def square_teeth(
    boxes: list[tuple[float, float, float, float]], h: float = 0.25, size: float = 16.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Height field with pyramid-like 'teeth' z = 2 min(1 - u^2, 1 - w^2) on axis-aligned
    boxes (x0, x1, y0, y1) whose sides lie on grid lines, so the concave crease where a
    tooth meets the flat gum runs exactly along mesh edges.  Returns vertices, faces and
    the true instance per FACE (1.. per box, 0 gum)."""
    k = int(round(size / h))
    xs, ys = np.meshgrid(np.arange(k + 1) * h, np.arange(k + 1) * h, indexing="ij")
    x, y = xs.ravel(), ys.ravel()
    z = np.zeros_like(x)
    for x0, x1, y0, y1 in boxes:
        u = (x - (x0 + x1) / 2) / ((x1 - x0) / 2)
        w = (y - (y0 + y1) / 2) / ((y1 - y0) / 2)
        inside = (np.abs(u) < 1) & (np.abs(w) < 1)
        z = np.where(inside, np.maximum(z, 2.0 * np.minimum(1 - u**2, 1 - w**2)), z)
    f = grid_faces(k, k)
    v = np.stack([x, y, z], axis=1)
    cen = v[f].mean(axis=1)
    truth = np.zeros(len(f), np.int64)
    for i, (x0, x1, y0, y1) in enumerate(boxes, start=1):
        truth[(cen[:, 0] > x0) & (cen[:, 0] < x1) & (cen[:, 1] > y0) & (cen[:, 1] < y1)] = i
    return v, f, truth


def shrink_faces(
    v: np.ndarray, f: np.ndarray, boxes: list[tuple[float, float, float, float]], by: float
) -> np.ndarray:
    cen = v[f].mean(axis=1)
    out = np.zeros(len(f), np.int64)
    for i, (x0, x1, y0, y1) in enumerate(boxes, start=1):
        inside = (
            (cen[:, 0] > x0 + by)
            & (cen[:, 0] < x1 - by)
            & (cen[:, 1] > y0 + by)
            & (cen[:, 1] < y1 - by)
        )
        out[inside] = i
    return out


BOX = [(5.0, 11.0, 5.0, 11.0)]


@pytest.mark.parametrize("capacity", ["curvature", "fcc"])
def test_face_cut_recovers_the_true_face_labels_on_a_crease_along_edges(capacity: str) -> None:
    v, f, truth = square_teeth(BOX)
    H = mean_curvature(v, f)
    pre = shrink_faces(v, f, BOX, 1.0)
    assert np.sum(pre != truth) > 300
    out = refine_faces(v, f, pre, H, capacity=capacity, band_mm=3.5, on="faces")
    assert out.dtype == np.int32 and out.shape == (len(f),)
    # the two box-corner triangles lie flat on the gum plane: either label is right
    flat = (truth > 0) & (v[f][:, :, 2] == 0).all(axis=1)
    assert flat.sum() == 2
    assert np.array_equal(out[~flat], truth[~flat])


def test_face_cut_is_exact_where_the_vertex_cut_is_not() -> None:
    v, f, truth = square_teeth(BOX)
    H = mean_curvature(v, f)
    pre_f = shrink_faces(v, f, BOX, 1.0)
    pre_v = vertex_labels_from_face_labels(f, pre_f, len(v))
    from toothseg.geometry.labels import face_labels_from_vertex_labels

    by_vertices = face_labels_from_vertex_labels(f, refine(v, f, pre_v, H, band_mm=3.5))
    by_faces = refine_faces(v, f, pre_v, H, band_mm=3.5, on="vertices")
    flat = (truth > 0) & (v[f][:, :, 2] == 0).all(axis=1)
    assert np.sum((by_vertices != truth) & ~flat) > 20  # vertex labels cannot express the face cut
    assert np.array_equal(by_faces[~flat], truth[~flat])


def test_face_cut_two_touching_teeth_no_overlap_and_connected() -> None:
    boxes = [(3.0, 8.0, 5.0, 11.0), (8.0, 13.0, 5.0, 11.0)]  # share the side x = 8
    v, f, truth = square_teeth(boxes)
    H = mean_curvature(v, f)
    pre = shrink_faces(v, f, boxes, 1.0)
    out = refine_faces(v, f, pre, H, band_mm=3.5, on="faces")
    assert set(np.unique(out).tolist()) == {0, 1, 2}
    flat = (truth > 0) & (v[f][:, :, 2] == 0).all(axis=1)  # box corners lying on the gum plane
    assert np.sum(out[~flat] != truth[~flat]) <= 4
    g = dual_graph(v, f)
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    for t in (1, 2):
        s = (out[g.fa] == t) & (out[g.fb] == t)
        adj = csr_matrix((np.ones(s.sum()), (g.fa[s], g.fb[s])), shape=(len(f), len(f)))
        _, cc = connected_components(adj, directed=False)
        assert len(np.unique(cc[out == t])) == 1


@pytest.mark.parametrize("capacity", ["curvature", "fcc"])
def test_face_cut_on_a_paraboloid_bump(capacity: str) -> None:
    centres = [(8.0, 8.0)]
    v, f, truth_v = bump_grid(centres)
    H = mean_curvature(v, f)
    cen = v[f].mean(axis=1)
    r = np.hypot(cen[:, 0] - 8.0, cen[:, 1] - 8.0)
    truth = (r < 3.0).astype(np.int64)
    free = np.abs(r - 3.0) < 0.3  # faces straddling the circular crease: either label
    pre = np.where(r < 1.8, 1, 0)
    out = refine_faces(v, f, pre, H, capacity=capacity, band_mm=2.5)
    assert np.sum((pre != truth) & ~free) > 300
    assert np.array_equal(out[~free], truth[~free])
    # the vertex-label input path gives the same cut
    out_v = refine_faces(v, f, shrink(v, truth_v, centres, 1.8), H, capacity=capacity, band_mm=2.5)
    assert np.array_equal(out_v[~free], truth[~free])


def test_one_face_holes_and_spikes_are_filled() -> None:
    v, f, truth = square_teeth(BOX)
    H = mean_curvature(v, f)
    g = dual_graph(v, f)
    pre = truth.copy()
    # a gum face deep inside the tooth
    inner = np.flatnonzero(
        (truth == 1) & (g.nbr >= 0).all(axis=1) & (truth[g.nbr] == 1).all(axis=1)
    )
    pre[inner[len(inner) // 2]] = 0
    out = refine_faces(v, f, pre, H, on="faces", band_mm=1.0)
    assert np.array_equal(out, truth)


def test_vertex_labels_from_face_labels_majority_and_ties() -> None:
    # a fan of 4 faces around vertex 0, vertices 1..4 on the rim, vertex 5 unused
    f = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 1]])
    out = vertex_labels_from_face_labels(f, np.array([0, 0, 7, 7]), 6)
    assert out.dtype == np.int32 and out.shape == (6,)
    assert out[0] == 7  # 2 gum vs 2 tooth: the tooth wins
    assert out[2] == 0 and out[4] == 7  # vertex 2: faces 0, 1 (gum); vertex 4: faces 2, 3
    assert out[1] == 7 and out[3] == 7  # 1 gum vs 1 tooth ties
    assert out[5] == 0
    assert vertex_labels_from_face_labels(f, np.array([0, 3, 3, 0]), 6)[0] == 3
    assert vertex_labels_from_face_labels(f, np.array([0, 0, 0, 3]), 6)[0] == 0  # majority
    assert vertex_labels_from_face_labels(f, np.array([5, 3, 3, 5]), 6)[0] == 5  # larger tooth


def test_vertex_labels_from_face_labels_matches_brute_force() -> None:
    v, f, _ = square_teeth(BOX, size=4.0)
    rng = np.random.default_rng(0)
    fl = rng.integers(0, 4, len(f))
    out = vertex_labels_from_face_labels(f, fl, len(v))
    for i in range(len(v)):
        labs = fl[np.any(f == i, axis=1)]
        cnt = np.bincount(labs, minlength=4)
        best = np.flatnonzero(cnt == cnt.max())
        assert out[i] == best.max()


def test_refine_faces_bad_inputs_raise() -> None:
    v, f, truth = square_teeth(BOX, size=4.0)
    H = np.zeros(len(v))
    with pytest.raises(ValueError):
        refine_faces(v, f, truth, H, capacity="bogus")
    with pytest.raises(ValueError):
        refine_faces(v, f, truth[:-1], H)
    with pytest.raises(ValueError):
        refine_faces(v, f, truth, H[:-1])
    with pytest.raises(ValueError):
        refine_faces(v, f, truth, H, band_mm=0.0)
    with pytest.raises(ValueError):
        refine_faces(v, f, -truth - 1, H)
    with pytest.raises(ValueError):
        refine_faces(v, f, truth, H, on="edges")
    with pytest.raises(ValueError):
        vertex_labels_from_face_labels(f, -np.ones(len(f), int), len(v))
    with pytest.raises(ValueError):
        vertex_labels_from_face_labels(f, np.zeros(3, int), len(v))


def test_merge_fragments_joins_slivers_and_caps_tooth_count() -> None:
    from toothseg.auto.refine import merge_fragments

    # a strip of 40 unit squares (80 faces) in a row: teeth of 4 squares each,
    # tooth 4 split into a big part and a one-square sliver with its own id
    nx = 40
    xs, ys = np.meshgrid(np.arange(nx + 1, dtype=float), [0.0, 1.0], indexing="ij")
    v = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)])
    idx = np.arange((nx + 1) * 2).reshape(nx + 1, 2)
    f = np.concatenate(
        [
            np.column_stack([idx[:-1, 0], idx[1:, 0], idx[1:, 1]]),
            np.column_stack([idx[:-1, 0], idx[1:, 1], idx[:-1, 1]]),
        ]
    )
    square = np.concatenate([np.arange(nx), np.arange(nx)])
    lab = (square // 8 + 1).astype(np.int32)  # 5 teeth of 8 squares
    lab[square == 31] = 99  # one-square sliver of tooth 4 (squares 24..31)
    out = merge_fragments(v, f, lab)
    assert (out[square == 31] == 4).all()
    assert set(np.unique(out)) == set(range(1, 6))
    capped = merge_fragments(v, f, lab, max_teeth=4)
    assert len(np.unique(capped[capped > 0])) == 4
    assert (capped[square == 31] == 4).all()  # merged before the cap


def test_crease_curvature_widens_concavity_only_on_fine_meshes() -> None:
    from toothseg.geometry.curvature import crease_curvature

    def grid(step: float):
        n = 21
        xs, ys = np.meshgrid(np.arange(n) * step, np.arange(n) * step, indexing="ij")
        v = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)])
        return v, grid_faces(n - 1, n - 1)

    v, f = grid(0.9)
    h = np.zeros(len(v))
    h[220] = -2.0  # one concave vertex in the middle
    assert np.array_equal(crease_curvature(v, f, h), h)  # coarse: unchanged
    v, f = grid(0.2)
    out = crease_curvature(v, f, h)
    assert out[220] == -2.0  # never less concave than itself
    ring = np.unique(f[(f == 220).any(axis=1)])
    ring = ring[ring != 220]
    assert (out[ring] < 0).all()  # the valley widened to its one-ring
    far = np.setdiff1d(np.arange(len(v)), np.append(ring, 220))
    assert (out[far] == 0).all()
    assert (out <= h).all()


def test_both_max_flow_backends_cut_the_same(monkeypatch: pytest.MonkeyPatch) -> None:
    """PyMaxflow (Boykov-Kolmogorov) when installed, scipy's Dinic otherwise: same minimum cut."""
    from toothseg.auto.refine import _min_cut_source_side, _pymaxflow

    rng = np.random.default_rng(0)
    side = 60
    idx = np.arange(side * side).reshape(side, side)
    ei = np.concatenate([idx[:, :-1].ravel(), idx[:-1, :].ravel()])
    ej = np.concatenate([idx[:, 1:].ravel(), idx[1:, :].ravel()])
    cap = rng.random(len(ei)) + 0.01
    monkeypatch.setenv("TOOTHSEG_MAXFLOW", "scipy")
    assert _pymaxflow() is None
    a = _min_cut_source_side(side * side, ei, ej, cap, idx[:, 0], idx[:, -1])
    monkeypatch.delenv("TOOTHSEG_MAXFLOW")
    b = _min_cut_source_side(side * side, ei, ej, cap, idx[:, 0], idx[:, -1])
    assert a[idx[:, 0]].all() and not a[idx[:, -1]].any()
    assert b[idx[:, 0]].all() and not b[idx[:, -1]].any()
    assert np.isclose(cap[a[ei] != a[ej]].sum(), cap[b[ei] != b[ej]].sum(), rtol=1e-5)
    # and the refinement built on it gives the same teeth either way
    v, f, truth = square_teeth(BOX)
    H = mean_curvature(v, f)
    pre = shrink_faces(v, f, BOX, 1.0)
    fast = refine_faces(v, f, pre, H, band_mm=3.5, on="faces")
    monkeypatch.setenv("TOOTHSEG_MAXFLOW", "scipy")
    slow = refine_faces(v, f, pre, H, band_mm=3.5, on="faces")
    assert np.mean(fast == slow) > 0.999
