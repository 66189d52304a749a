"""Geometry image: rasterise the uv mesh and encode curvature (paper 000, Eq. 6).

Pixel convention
----------------
Pixel ``(row, col)`` of an ``(H, W)`` image has its centre at

    u = (col + 0.5) * aspect / W,    v = (row + 0.5) / H

so row 0 is at ``v`` near 0 (the longer, buccal boundary half in
:func:`toothseg.auto.parameterize.harmonic_rectangle`) and column 0 at ``u`` near 0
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
    x0, x1, x2 = px[f[:, 0]], px[f[:, 1]], px[f[:, 2]]
    y0, y1, y2 = py[f[:, 0]], py[f[:, 1]], py[f[:, 2]]
    c0 = np.clip(np.ceil(np.minimum(np.minimum(x0, x1), x2) - 1e-9), 0, Ww - 1).astype(np.int64)
    c1 = np.clip(np.floor(np.maximum(np.maximum(x0, x1), x2) + 1e-9), 0, Ww - 1).astype(np.int64)
    r0 = np.clip(np.ceil(np.minimum(np.minimum(y0, y1), y2) - 1e-9), 0, Hh - 1).astype(np.int64)
    r1 = np.clip(np.floor(np.maximum(np.maximum(y0, y1), y2) + 1e-9), 0, Hh - 1).astype(np.int64)
    nc = np.maximum(c1 - c0 + 1, 0)
    nr = np.maximum(r1 - r0 + 1, 0)
    # the clip can make a box outside the image non-empty; the inside test rejects those
    d1x, d1y = x1 - x0, y1 - y0
    d2x, d2y = x2 - x0, y2 - y0
    det = d1x * d2y - d1y * d2x
    cnt = np.where(np.abs(det) > 1e-14, nc * nr, 0)
    inv = np.zeros_like(det)
    np.divide(1.0, det, out=inv, where=cnt > 0)
    tri = (x0, y0, d1x, d1y, d2x, d2y, inv)
    # small boxes: test every pixel of the box; larger ones: only each row's span
    small = np.flatnonzero((cnt > 0) & (cnt <= _BOX_MAX))
    large = np.flatnonzero(cnt > _BOX_MAX)
    flat_pix = pix2face.reshape(-1)
    flat_bary = bary.reshape(-1, 3)
    for fid, rr, cc in (
        _box_candidates(small, c0, r0, nc, cnt),
        _span_candidates(large, X=(x0, x1, x2), Y=(y0, y1, y2), c0=c0, c1=c1, r0=r0, nr=nr),
    ):
        if len(fid) == 0:
            continue
        fid, flat, bb = _inside(fid, rr, cc, tri, Ww)
        # a centre on a shared edge goes to the face with the larger id (candidates are
        # face-major, and the fancy assignment keeps the last write for both arrays)
        win = fid > flat_pix[flat]
        flat_pix[flat[win]] = fid[win]
        flat_bary[flat[win]] = bb[win]
    return pix2face, bary


_BOX_MAX = 6  # faces with at most this many pixel centres in their box test the whole box


def _box_candidates(
    ids: np.ndarray, c0: np.ndarray, r0: np.ndarray, nc: np.ndarray, cnt: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every pixel centre of each face's box: (face, row, col), face-major then row-major."""
    cn = cnt[ids]
    loc = np.repeat(np.arange(len(ids)), cn)
    k = np.arange(len(loc)) - (np.cumsum(cn) - cn)[loc]
    fid = ids[loc]
    ncf = nc[fid]
    dr = k // ncf
    return fid, r0[fid] + dr, c0[fid] + (k - dr * ncf)


def _span_candidates(
    ids: np.ndarray,
    X: tuple[np.ndarray, np.ndarray, np.ndarray],
    Y: tuple[np.ndarray, np.ndarray, np.ndarray],
    c0: np.ndarray,
    c1: np.ndarray,
    r0: np.ndarray,
    nr: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per (face, pixel row), the pixel centres within the triangle's span on that row
    (0.01 px margin; the barycentric test decides): (face, row, col), face-major.
    """
    nrg = nr[ids]
    lr = np.repeat(np.arange(len(ids)), nrg)
    fr = ids[lr]
    row = r0[fr] + (np.arange(len(lr)) - (np.cumsum(nrg) - nrg)[lr])
    xs = [x[fr] for x in X]
    ys = [y[fr] for y in Y]
    ymin = np.minimum(np.minimum(ys[0], ys[1]), ys[2])
    ymax = np.maximum(np.maximum(ys[0], ys[1]), ys[2])
    yq = np.clip(row, ymin, ymax)  # rows just outside the y-range (tolerance) use its end
    xl = np.full(len(lr), np.inf)
    xr = np.full(len(lr), -np.inf)
    for a, b in ((0, 1), (1, 2), (2, 0)):
        xa, ya, xb, yb = xs[a], ys[a], xs[b], ys[b]
        dy = yb - ya
        on = (yq >= np.minimum(ya, yb)) & (yq <= np.maximum(ya, yb))
        flat = dy == 0
        xe = xa + (yq - ya) / np.where(flat, 1.0, dy) * (xb - xa)
        xl = np.where(on, np.minimum(xl, np.where(flat, np.minimum(xa, xb), xe)), xl)
        xr = np.where(on, np.maximum(xr, np.where(flat, np.maximum(xa, xb), xe)), xr)
    ok = np.isfinite(xl) & np.isfinite(xr)
    cs = np.maximum(np.ceil(np.where(ok, xl, 0.0) - 0.01), c0[fr]).astype(np.int64)
    ce = np.minimum(np.floor(np.where(ok, xr, -1.0) + 0.01), c1[fr]).astype(np.int64)
    ns = np.where(ok, np.maximum(ce - cs + 1, 0), 0)
    lp = np.repeat(np.arange(len(lr)), ns)
    cc = cs[lp] + (np.arange(len(lp)) - (np.cumsum(ns) - ns)[lp])
    return fr[lp], row[lp], cc


def _inside(
    fid: np.ndarray, rr: np.ndarray, cc: np.ndarray, tri: tuple[np.ndarray, ...], width: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Keep the candidates whose barycentric coordinates are all >= -1e-9.

    Returns (face, flat pixel index, bary (k, 3) float32).
    """
    x0, y0, d1x, d1y, d2x, d2y, inv = (t[fid] for t in tri)
    qx = cc - x0
    qy = rr - y0
    b1 = (qx * d2y - qy * d2x) * inv
    b2 = (d1x * qy - d1y * qx) * inv
    b0 = 1.0 - b1 - b2
    tol = -1e-9
    inside = (b0 >= tol) & (b1 >= tol) & (b2 >= tol)
    bb = np.stack([b0[inside], b1[inside], b2[inside]], axis=1)
    bb = np.clip(bb, 0.0, 1.0)
    bb /= bb.sum(axis=1, keepdims=True)
    return fid[inside], rr[inside] * width + cc[inside], bb.astype(np.float32)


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
