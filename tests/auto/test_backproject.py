"""Tests of toothseg.auto.backproject."""

from __future__ import annotations

import numpy as np
import pytest
from meshes import grid_faces

from toothseg.auto.backproject import image_to_faces, propagate_over_mesh
from toothseg.eval.vertex_level import image_to_vertices


def grid(nx: int, ny: int) -> tuple[np.ndarray, np.ndarray]:
    """Regular triangulated (nx+1) x (ny+1) grid on [0, nx] x [0, ny]."""
    xs, ys = np.meshgrid(np.arange(nx + 1.0), np.arange(ny + 1.0), indexing="ij")
    v = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], axis=1)
    return v, grid_faces(nx, ny)


def test_one_pixel_per_face_recovers_face_majority() -> None:
    v, f = grid(6, 4)
    m = len(f)
    # image: one pixel per face, faces with centroid x < 3 are instance 2
    cx = v[f].mean(axis=1)[:, 0]
    img = np.where(cx < 3, 2, 0).astype(np.int32).reshape(1, m)
    p2f = np.arange(m, dtype=np.int64).reshape(1, m)
    out = image_to_vertices(img, p2f, f, len(v))
    assert out.dtype == np.int32 and out.shape == (len(v),)
    x = v[:, 0]
    assert np.all(out[x < 2.5] == 2)
    assert np.all(out[x > 3.5] == 0)


def test_barycentric_weights_decide_between_two_pixels() -> None:
    # a single triangle seen by two pixels with different labels
    f = np.array([[0, 1, 2]])
    img = np.array([[1, 2]], np.int32)
    p2f = np.array([[0, 0]], np.int64)
    bary = np.array([[[0.8, 0.1, 0.1], [0.1, 0.1, 0.8]]], np.float32)
    out = image_to_vertices(img, p2f, f, 3, bary=bary)
    # vertex 1 has equal weight from both pixels: the tie goes to the smaller label
    assert out.tolist() == [1, 1, 2]
    # without weights every vertex gets a tie, broken by the smaller label
    assert image_to_vertices(img, p2f, f, 3).tolist() == [1, 1, 1]


def test_unvoted_vertices_take_neighbour_labels() -> None:
    v, f = grid(10, 3)
    cx = v[f].mean(axis=1)[:, 0]
    # only faces near the two ends are seen by pixels
    seen = np.flatnonzero((cx < 2) | (cx > 8))
    img = np.where(cx[seen] < 5, 3, 5).astype(np.int32)[None, :]
    p2f = seen.astype(np.int64)[None, :]
    out = image_to_vertices(img, p2f, f, len(v))
    assert np.all(out[v[:, 0] <= 3] == 3)
    assert np.all(out[v[:, 0] >= 7] == 5)
    assert set(np.unique(out).tolist()) == {3, 5}


def test_component_without_votes_is_gum() -> None:
    v1, f1 = grid(2, 2)
    v = np.concatenate([v1, v1 + [10, 0, 0]])
    f = np.concatenate([f1, f1 + len(v1)])
    img = np.full((1, len(f1)), 4, np.int32)
    p2f = np.arange(len(f1), dtype=np.int64)[None, :]
    out = image_to_vertices(img, p2f, f, len(v))
    assert np.all(out[: len(v1)] == 4) and np.all(out[len(v1) :] == 0)


def test_propagate_over_mesh_spreads_in_rounds() -> None:
    v, f = grid(5, 1)
    lab = np.zeros(len(v), int)
    known = np.zeros(len(v), bool)
    known[0] = True
    lab[0] = 7
    out = propagate_over_mesh(lab, known, f)
    assert np.all(out == 7)


def test_bad_inputs_raise() -> None:
    v, f = grid(2, 2)
    with pytest.raises(ValueError):
        image_to_vertices(np.zeros((2, 2), np.int32), np.zeros((3, 2), np.int64), f, len(v))
    with pytest.raises(ValueError):
        image_to_vertices(np.zeros((1, 2), np.int32), np.array([[0, 99]]), f, len(v))
    with pytest.raises(ValueError):
        image_to_vertices(np.zeros((1, 2), np.int32), np.zeros((1, 2), np.int64), f, 3)
    with pytest.raises(ValueError):
        image_to_vertices(-np.ones((1, 2), np.int32), np.zeros((1, 2), np.int64), f, len(v))


def test_image_to_faces_majority_of_pixels_and_unseen_faces() -> None:
    v, f = grid(10, 3)
    m = len(f)
    cx = v[f].mean(axis=1)[:, 0]
    # faces with centroid x < 5 are tooth 3; each seen face gets 3 pixels, one of them wrong
    seen = np.flatnonzero((cx < 2) | (cx > 8))
    lab = np.where(cx[seen] < 5, 3, 0)
    img = np.stack([lab, lab, np.where(lab == 3, 0, 3)]).astype(np.int32)
    p2f = np.stack([seen, seen, seen]).astype(np.int64)
    out = image_to_faces(img, p2f, f)
    assert out.dtype == np.int32 and out.shape == (m,)
    assert np.array_equal(out[seen], lab)
    # unseen faces take their neighbours' labels
    assert np.all(out[cx < 4] == 3) and np.all(out[cx > 6] == 0)


def test_image_to_faces_one_pixel_per_face_is_exact() -> None:
    v, f = grid(6, 4)
    rng = np.random.default_rng(1)
    lab = rng.integers(0, 5, len(f)).astype(np.int32)
    out = image_to_faces(lab[None, :], np.arange(len(f), dtype=np.int64)[None, :], f)
    assert np.array_equal(out, lab)


def test_image_to_faces_bad_inputs_raise() -> None:
    _, f = grid(2, 2)
    with pytest.raises(ValueError):
        image_to_faces(np.zeros((1, 2), np.int32), np.array([[0, 99]]), f)
    with pytest.raises(ValueError):
        image_to_faces(-np.ones((1, 2), np.int32), np.zeros((1, 2), np.int64), f)
