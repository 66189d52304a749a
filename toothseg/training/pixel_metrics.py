"""Image-level metrics of a predicted instance map against shrunk target teeth (numpy)."""

from __future__ import annotations

import numpy as np


def instance_scores(pred: np.ndarray, truth: np.ndarray) -> dict[str, int]:
    """Match predicted instances to true (shrunk) teeth.

    Parameters
    ----------
    pred : (H, W) int
        Predicted instances, 0 = background.
    truth : (H, W) int
        True tooth ids (e.g. FDI of the shrunk teeth), 0 = background.

    Returns
    -------
    dict
        ``teeth`` number of true teeth; ``found`` teeth with a predicted instance of
        IoU > 0.5; ``merged`` teeth whose best-covering instance also covers > 30 % of
        another tooth; ``split`` teeth covered > 20 % each by two or more instances;
        ``spurious`` predicted instances overlapping no tooth by > 50 % of their area.
    """
    p = pred.astype(np.int64).ravel()
    t = truth.astype(np.int64).ravel()
    tids = np.unique(t[t > 0])
    pids = np.unique(p[p > 0])
    out = {"teeth": int(tids.size), "found": 0, "merged": 0, "split": 0, "spurious": 0}
    if tids.size == 0:
        out["spurious"] = int(pids.size)
        return out
    ti = np.searchsorted(tids, t)
    ti = np.where(t > 0, ti, -1)
    pi = np.searchsorted(pids, p) if pids.size else np.zeros_like(p)
    pi = np.where(p > 0, pi, -1)
    inter = np.zeros((tids.size, max(pids.size, 1)), np.int64)
    both = (ti >= 0) & (pi >= 0)
    np.add.at(inter, (ti[both], pi[both]), 1)
    t_area = np.bincount(ti[ti >= 0], minlength=tids.size)
    p_area = np.bincount(pi[pi >= 0], minlength=max(pids.size, 1))
    if pids.size == 0:
        return out
    iou = inter / np.maximum(t_area[:, None] + p_area[None, :] - inter, 1)
    out["found"] = int((iou.max(axis=1) > 0.5).sum())
    cover = inter / np.maximum(t_area[:, None], 1)  # fraction of tooth i inside instance j
    best = np.argmax(cover, axis=1)
    multi = (cover > 0.3).sum(axis=0)  # teeth substantially inside each instance
    out["merged"] = int((multi[best] >= 2).sum())
    out["split"] = int(((cover > 0.2).sum(axis=1) >= 2).sum())
    frac_on_teeth = inter.sum(axis=0) / np.maximum(p_area, 1)
    out["spurious"] = int((frac_on_teeth < 0.5).sum())
    return out


def pixel_accuracy(
    tooth_pred: np.ndarray, tooth_true: np.ndarray, weight: np.ndarray | None = None
) -> float:
    """Fraction of pixels whose tooth/background call matches (pixels with weight 0 ignored)."""
    ok = (tooth_pred > 0) == (tooth_true > 0)
    if weight is not None:
        m = weight > 0
        return float(ok[m].mean()) if m.any() else 1.0
    return float(ok.mean())
