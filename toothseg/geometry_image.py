"""Geometry image: rasterise the uv mesh and encode curvature (paper 000, Eq. 6).

Pixel convention
----------------
Pixel ``(row, col)`` of an ``(H, W)`` image has its centre at

    u = (col + 0.5) * aspect / W,    v = (row + 0.5) / H

so row 0 is at ``v`` near 0 (the longer, buccal boundary half in
:func:`toothseg.parameterize.harmonic_rectangle`) and column 0 at ``u`` near 0
(``ends[0]``).  A pixel belongs to the face that contains its centre (a centre
on a shared edge goes to one of the faces); pixels whose centre lies in no
face get ``-1``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from toothseg.errors import InvalidMeshError

__all__ = ["GeometryImage", "encode_curvature", "rasterize", "build_geometry_image"]


@dataclass
class GeometryImage:
    """Result of :func:`build_geometry_image`.

    Attributes
    ----------
    image : (H, W) float32
        ``raw`` after global contrast normalisation over the covered pixels
        (zero mean, unit standard deviation); 0 outside.
    raw : (H, W) float32
        Encoded curvature (Eq. 6, 0..255) interpolated barycentrically at the
        pixel centres; 0 outside.
    pix2face : (H, W) int64
        Face under each pixel centre, -1 outside.
    bary : (H, W, 3) float32
        Barycentric coordinates of the pixel centre in that face (0 outside).
    valid : (H, W) bool
        ``pix2face >= 0``.
    """

    image: np.ndarray
    raw: np.ndarray
    pix2face: np.ndarray
    bary: np.ndarray
    valid: np.ndarray


def encode_curvature(H: np.ndarray) -> np.ndarray:
    """Eq. 6: ``255 * (tanh(H) + 1) / 2``, float64 in (0, 255), same shape as ``H``."""
    h = np.asarray(H, dtype=np.float64)
    return 255.0 * (np.tanh(h) + 1.0) / 2.0


def rasterize(
    uv: np.ndarray,
    faces: np.ndarray,
    shape: tuple[int, int] = (256, 1024),
    aspect: float = 4.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Which face covers each pixel centre, and where in it.

    Vectorised: each face's pixel-centre bounding box is expanded into
    candidate pixels (``np.repeat``), which are kept when the barycentric
    coordinates are all >= -1e-9.

    Parameters
    ----------
    uv : (n, 2) float64
        ``u`` in [0, aspect], ``v`` in [0, 1].
    faces : (m, 3) int64
    shape : (H, W)
    aspect : float
        Width of the uv domain (``u`` range).

    Returns
    -------
    pix2face : (H, W) int64
        -1 where no face covers the pixel centre.
    bary : (H, W, 3) float32
    """
    uv = np.asarray(uv, dtype=np.float64)
    f = np.asarray(faces)
    if uv.ndim != 2 or uv.shape[1] != 2 or not np.isfinite(uv).all():
        raise InvalidMeshError(f"uv must be a finite (n, 2) array, got shape {uv.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise InvalidMeshError(f"faces must be an integer (m, 3) array, got {f.shape} {f.dtype}")
    f = f.astype(np.int64, copy=False)
    if len(f) and (f.min() < 0 or f.max() >= len(uv)):
        raise InvalidMeshError("face indices out of range of uv")
    Hh, Ww = int(shape[0]), int(shape[1])
    if Hh <= 0 or Ww <= 0 or not aspect > 0:
        raise InvalidMeshError(f"bad raster shape {shape} or aspect {aspect}")
    pix2face = np.full((Hh, Ww), -1, dtype=np.int64)
    bary = np.zeros((Hh, Ww, 3), dtype=np.float32)
    if len(f) == 0:
        return pix2face, bary
    # pixel coordinates in which pixel centres are integers
    px = uv[:, 0] * (Ww / aspect) - 0.5
    py = uv[:, 1] * Hh - 0.5
    X, Y = px[f], py[f]  # (m, 3)
    c0 = np.clip(np.ceil(X.min(1) - 1e-9), 0, Ww - 1).astype(np.int64)
    c1 = np.clip(np.floor(X.max(1) + 1e-9), 0, Ww - 1).astype(np.int64)
    r0 = np.clip(np.ceil(Y.min(1) - 1e-9), 0, Hh - 1).astype(np.int64)
    r1 = np.clip(np.floor(Y.max(1) + 1e-9), 0, Hh - 1).astype(np.int64)
    nc = np.maximum(c1 - c0 + 1, 0)
    nr = np.maximum(r1 - r0 + 1, 0)
    # the clip can make a box outside the image non-empty; the inside test rejects those
    x0, y0 = X[:, 0], Y[:, 0]
    d1x, d1y = X[:, 1] - x0, Y[:, 1] - y0
    d2x, d2y = X[:, 2] - x0, Y[:, 2] - y0
    det = d1x * d2y - d1y * d2x
    good = np.abs(det) > 1e-14
    cnt = np.where(good, nc * nr, 0)
    total = int(cnt.sum())
    if total == 0:
        return pix2face, bary
    fid = np.repeat(np.arange(len(f)), cnt)
    start = np.cumsum(cnt) - cnt
    k = np.arange(total) - np.repeat(start, cnt)
    ncf = nc[fid]
    cc = c0[fid] + k % ncf
    rr = r0[fid] + k // ncf
    qx = cc - x0[fid]
    qy = rr - y0[fid]
    inv = 1.0 / det[fid]
    b1 = (qx * d2y[fid] - qy * d2x[fid]) * inv
    b2 = (d1x[fid] * qy - d1y[fid] * qx) * inv
    b0 = 1.0 - b1 - b2
    tol = -1e-9
    inside = (b0 >= tol) & (b1 >= tol) & (b2 >= tol)
    rr, cc, fid = rr[inside], cc[inside], fid[inside]
    pix2face[rr, cc] = fid
    bb = np.stack([b0[inside], b1[inside], b2[inside]], axis=1)
    bb = np.clip(bb, 0.0, 1.0)
    bb /= bb.sum(axis=1, keepdims=True)
    bary[rr, cc] = bb.astype(np.float32)
    # duplicate hits (centre on a shared edge): fancy assignment keeps the last write for
    # both arrays in the same order, so pix2face and bary stay consistent
    return pix2face, bary


def build_geometry_image(
    vertices: np.ndarray,
    faces: np.ndarray,
    uv: np.ndarray,
    curvature: np.ndarray,
    shape: tuple[int, int] = (256, 1024),
    aspect: float = 4.0,
) -> GeometryImage:
    """Rasterise the curvature-encoded uv mesh into a geometry image.

    Parameters
    ----------
    vertices : (n, 3) float64
        Only used to check sizes (the image is built in uv).
    faces : (m, 3) int64
    uv : (n, 2) float64
    curvature : (n,) float64
        Signed mean curvature per vertex (1/mm).
    shape : (H, W)
    aspect : float

    Returns
    -------
    GeometryImage
    """
    n = len(np.asarray(vertices))
    cur = np.asarray(curvature, dtype=np.float64)
    if cur.shape != (n,) or np.asarray(uv).shape != (n, 2):
        raise InvalidMeshError(
            f"curvature {cur.shape} and uv {np.asarray(uv).shape} must match the {n} vertices"
        )
    pix2face, bary = rasterize(uv, faces, shape, aspect)
    valid = pix2face >= 0
    enc = encode_curvature(cur)
    f = np.asarray(faces, dtype=np.int64)
    raw = np.zeros(pix2face.shape, dtype=np.float32)
    fv = f[pix2face[valid]]
    raw[valid] = (enc[fv] * bary[valid]).sum(axis=1).astype(np.float32)
    image = np.zeros_like(raw)
    if valid.any():
        vals = raw[valid].astype(np.float64)
        sd = vals.std()
        image[valid] = ((vals - vals.mean()) / (sd if sd > 1e-12 else 1.0)).astype(np.float32)
    return GeometryImage(image=image, raw=raw, pix2face=pix2face, bary=bary, valid=valid)
