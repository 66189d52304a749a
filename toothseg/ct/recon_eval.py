"""Scores of complete teeth against a phantom pair's truth (benchmarks and tests).

* registration: RMS over the CT tooth surfaces of the distance between where the estimated
  and the true transform put each CT vertex (optical mm), rotation error (degrees), scale
  error (%);
* per tooth: Dice of the fused mesh, taken back to the CT grid by the *true* inverse
  transform and voxelised there, against the phantom's voxel truth; root length error
  against the truth scaled into the optical frame; closed, manifold, crossings;
* crown: the largest distance between an output crown vertex and its optical vertex.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def voxelize(
    vertices: np.ndarray, faces: np.ndarray, affine: np.ndarray, shape: tuple[int, ...]
) -> np.ndarray:
    """(I, J, K) bool: voxel centres inside a closed mesh (world mm), by ray parity along k.

    Every triangle is rasterised onto the (i, j) columns its projection covers; the k at
    which each column's ray crosses it toggles the inside state from there on.
    """
    inv = np.linalg.inv(affine)
    p = vertices @ inv[:3, :3].T + inv[:3, 3]
    tri = p[faces]  # (m, 3, 3) in index space
    lo = np.ceil(tri[:, :, :2].min(1)).astype(np.int64)
    hi = np.floor(tri[:, :, :2].max(1)).astype(np.int64)
    span = np.maximum(hi - lo + 1, 0)
    cnt = span[:, 0] * span[:, 1]
    fid = np.repeat(np.arange(len(faces)), cnt)
    k = np.arange(len(fid)) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    ci = lo[fid, 0] + k % np.maximum(span[fid, 0], 1)
    cj = lo[fid, 1] + k // np.maximum(span[fid, 0], 1)
    t = tri[fid]
    # barycentric coordinates of (ci, cj) in the projected triangle (tiny jitter avoids edges)
    x, y = ci + 1e-7, cj + 2.3e-7
    x0, y0 = t[:, 0, 0], t[:, 0, 1]
    x1, y1 = t[:, 1, 0], t[:, 1, 1]
    x2, y2 = t[:, 2, 0], t[:, 2, 1]
    den = (y1 - y2) * (x0 - x2) + (x2 - x1) * (y0 - y2)
    ok = np.abs(den) > 1e-12
    den = np.where(ok, den, 1.0)
    l0 = ((y1 - y2) * (x - x2) + (x2 - x1) * (y - y2)) / den
    l1 = ((y2 - y0) * (x - x2) + (x0 - x2) * (y - y2)) / den
    l2 = 1.0 - l0 - l1
    hit = ok & (l0 >= 0) & (l1 >= 0) & (l2 >= 0)
    z = l0 * t[:, 0, 2] + l1 * t[:, 1, 2] + l2 * t[:, 2, 2]
    ci, cj, z = ci[hit], cj[hit], z[hit]
    inb = (ci >= 0) & (ci < shape[0]) & (cj >= 0) & (cj < shape[1])
    ci, cj, z = ci[inb], cj[inb], z[inb]
    kk = np.clip(np.ceil(z).astype(np.int64), 0, shape[2])
    tog = np.zeros((shape[0], shape[1], shape[2] + 1), np.int32)
    np.add.at(tog, (ci, cj, kk), 1)
    result: np.ndarray = (np.cumsum(tog, axis=2)[:, :, : shape[2]] % 2) == 1
    return result


def rotation_error_deg(m_est: np.ndarray, m_true: np.ndarray) -> float:
    """Angle in degrees between the rotations of two 4×4 similarity transforms (scale removed)."""
    ra = m_est[:3, :3] / np.cbrt(np.linalg.det(m_est[:3, :3]))
    rb = m_true[:3, :3] / np.cbrt(np.linalg.det(m_true[:3, :3]))
    c = (np.trace(ra.T @ rb) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def registration_errors(
    m_est: np.ndarray, m_true: np.ndarray, points: np.ndarray
) -> dict[str, float]:
    """RMS (mm) over ``points`` (CT world) of est vs true image, rotation (deg), scale (%)."""
    a = points @ m_est[:3, :3].T + m_est[:3, 3]
    b = points @ m_true[:3, :3].T + m_true[:3, 3]
    s_est = np.cbrt(np.linalg.det(m_est[:3, :3]))
    s_true = np.cbrt(np.linalg.det(m_true[:3, :3]))
    return {
        "rms_mm": float(np.sqrt(((a - b) ** 2).sum(1).mean())),
        "rotation_deg": rotation_error_deg(m_est, m_true),
        "scale_pct": float(100.0 * abs(s_est / s_true - 1.0)),
    }


def score_complete(
    result: Any, pair: Any, m_true: np.ndarray, optical_vertices: np.ndarray
) -> dict[str, Any]:
    """Per-tooth and summary scores of a CompleteResult on a PhantomPair.

    ``m_true`` is the true CT -> optical matrix of this run and ``optical_vertices`` the
    scan that went in (the crown vertices are compared with it).
    """
    vol = pair.ct.volume
    inv = np.linalg.inv(m_true)
    s_true = float(np.cbrt(np.linalg.det(m_true[:3, :3])))
    per = {}
    crown_dev = 0.0
    for t in result.teeth:
        world = t.vertices @ inv[:3, :3].T + inv[:3, 3]
        truth = pair.ct.labels == t.fdi
        pred = voxelize(world, t.faces, vol.affine, vol.shape)
        d = 2.0 * float((pred & truth).sum()) / max(float(pred.sum() + truth.sum()), 1.0)
        if t.n_crown:
            crown_dev = max(
                crown_dev,
                float(np.abs(t.vertices[: t.n_crown] - optical_vertices[t.crown_ids]).max()),
            )
        tr = pair.ct.teeth.get(t.fdi)
        per[t.fdi] = {
            "dice": d,
            "fused": t.fused,
            "watertight": t.watertight,
            "manifold": t.manifold,
            "self_intersections": t.self_intersections,
            "root_length_error_mm": (t.root_length_mm - tr.root_length_mm * s_true) if tr else None,
        }
    errs = [
        abs(r["root_length_error_mm"])
        for r in per.values()
        if r["root_length_error_mm"] is not None
    ]
    return {
        "per_tooth": per,
        "min_dice": min((r["dice"] for r in per.values()), default=0.0),
        "mean_dice": float(np.mean([r["dice"] for r in per.values()])) if per else 0.0,
        "all_closed": all(r["watertight"] and r["manifold"] for r in per.values()),
        "crossing_teeth": sum(r["self_intersections"] > 0 for r in per.values()),
        "fused_teeth": sum(r["fused"] for r in per.values()),
        "crown_vertex_max_dev_mm": crown_dev,
        "root_length_mae_mm": float(np.mean(errs)) if errs else float("nan"),
        "root_length_max_mm": float(np.max(errs)) if errs else float("nan"),
        "n_teeth": len(per),
    }
