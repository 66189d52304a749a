"""Rasterisation and geometry image."""

from __future__ import annotations

import numpy as np
from scipy.spatial import Delaunay

from toothseg.auto.geometry_image import build_geometry_image, encode_curvature, rasterize


def _centres(shape, aspect):
    H, W = shape
    u = (np.arange(W) + 0.5) * aspect / W
    v = (np.arange(H) + 0.5) / H
    return np.meshgrid(u, v)


def test_encode_curvature() -> None:
    assert np.allclose(encode_curvature(np.array([0.0, 1e9, -1e9])), [127.5, 255.0, 0.0])
    assert np.isclose(encode_curvature(np.array([1.0]))[0], 255 * (np.tanh(1) + 1) / 2)


def test_two_triangle_square_covers_everything_and_centres_inside() -> None:
    uv = np.array([[0, 0], [4, 0], [4, 1], [0, 1]], float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    shape = (32, 128)
    p2f, bary = rasterize(uv, f, shape, 4.0)
    assert (p2f >= 0).all()
    U, V = _centres(shape, 4.0)
    # reconstruct each pixel centre from its barycentric coordinates
    rec = np.einsum("hwk,hwkd->hwd", bary.astype(np.float64), uv[f[p2f]])
    assert np.allclose(rec[..., 0], U, atol=1e-5) and np.allclose(rec[..., 1], V, atol=1e-5)
    assert (bary >= 0).all() and np.allclose(bary.sum(-1), 1, atol=1e-6)
    # the face is right: below the diagonal v < u/4 is face 0
    assert ((p2f == 0) == (V < U / 4)).sum() >= p2f.size - 2 * 128


def test_partial_cover_and_empty() -> None:
    uv = np.array([[0.5, 0.25], [1.5, 0.25], [0.5, 0.75]], float)
    p2f, _ = rasterize(uv, np.array([[0, 1, 2]]), (64, 256), 4.0)
    U, V = _centres((64, 256), 4.0)
    inside = (U > 0.5) & (V > 0.25) & ((U - 0.5) + (V - 0.25) * 2 < 1.0)
    assert ((p2f == 0) == inside).mean() > 0.99
    assert (p2f[~inside & (np.abs(U - 0.5) > 0.02) & (np.abs(V - 0.25) > 0.02)] == -1).all()


def test_dense_random_triangulation_leaves_no_holes() -> None:
    rng = np.random.default_rng(0)
    pts = rng.uniform([0, 0], [4, 1], (100_000, 2))
    corners = np.array([[0, 0], [4, 0], [4, 1], [0, 1]], float)
    t = np.linspace(0, 1, 50)[1:-1]
    edges = np.concatenate(
        [np.c_[4 * t, 0 * t], np.c_[4 * t, 0 * t + 1], np.c_[0 * t, t], np.c_[0 * t + 4, t]]
    )
    uv = np.vstack([corners, edges, pts])
    f = Delaunay(uv).simplices
    assert len(f) > 190_000
    p2f, bary = rasterize(uv, f)
    assert p2f.shape == (256, 1024) and bary.shape == (256, 1024, 3)
    assert (p2f >= 0).all()
    U, V = _centres((256, 1024), 4.0)
    rec = np.einsum("hwk,hwkd->hwd", bary.astype(np.float64), uv[f[p2f]])
    assert np.abs(rec[..., 0] - U).max() < 1e-4 and np.abs(rec[..., 1] - V).max() < 1e-4


def test_build_geometry_image_interpolates_and_normalises() -> None:
    uv = np.array([[0, 0], [4, 0], [4, 1], [0, 1]], float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    verts = np.c_[uv, np.zeros(4)]
    # curvature linear in u through the encoding: raw must be linear too
    H = np.arctanh(np.array([-0.5, 0.5, 0.5, -0.5]))
    g = build_geometry_image(verts, f, uv, H, shape=(16, 64))
    assert g.valid.all()
    U, _ = _centres((16, 64), 4.0)
    expect = 255 * ((-0.5 + U / 4.0) + 1) / 2
    assert np.allclose(g.raw, expect, atol=1e-3)
    assert abs(g.image[g.valid].mean()) < 1e-5 and abs(g.image[g.valid].std() - 1) < 1e-4
    assert (
        g.raw.dtype == np.float32 and g.image.dtype == np.float32 and g.pix2face.dtype == np.int64
    )


def test_rasterize_matches_brute_force_point_in_triangle() -> None:
    # mixed sizes: a coarse Delaunay (large faces, row spans) and a fine patch (small boxes)
    rng = np.random.default_rng(5)
    pts = np.vstack(
        [rng.uniform([0, 0], [4, 1], (60, 2)), rng.uniform([1, 0.2], [1.5, 0.5], (800, 2))]
    )
    pts = np.vstack([pts, [[0, 0], [4, 0], [4, 1], [0, 1]]])
    f = Delaunay(pts).simplices.astype(np.int64)
    H, W = 48, 192
    p2f, bary = rasterize(pts, f, shape=(H, W), aspect=4.0)
    # brute force: the largest face id whose barycentric coordinates are all >= -1e-9
    cx = (np.arange(W) + 0.5) * 4.0 / W
    cy = (np.arange(H) + 0.5) / H
    X, Y = np.meshgrid(cx, cy)
    q = np.stack([X.ravel(), Y.ravel()], 1)
    a, b, c = pts[f[:, 0]], pts[f[:, 1]], pts[f[:, 2]]
    d1, d2 = b - a, c - a
    det = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    best = np.full(len(q), -1)
    for t in range(len(f)):
        rel = q - a[t]
        b1 = (rel[:, 0] * d2[t, 1] - rel[:, 1] * d2[t, 0]) / det[t]
        b2 = (d1[t, 0] * rel[:, 1] - d1[t, 1] * rel[:, 0]) / det[t]
        ins = (b1 >= -1e-9) & (b2 >= -1e-9) & (1 - b1 - b2 >= -1e-9)
        best[ins] = t
    assert (p2f.ravel() >= 0).all()
    assert np.array_equal(p2f.ravel(), best)
    # the barycentric coordinates reproduce the pixel centres
    rec = (bary.reshape(-1, 3)[:, :, None] * pts[f[p2f.ravel()]]).sum(1)
    assert np.abs(rec - q).max() < 1e-5
