"""Scores of a CT reconstruction against a phantom's truth (benchmarks and tests).

Matching: every true tooth is matched to the predicted tooth that covers most of its
voxels. A true tooth is *found* when that overlap has Dice >= 0.5. Two true teeth are
*merged* when they are matched to the same prediction and each covers at least 20 % of it.
FDI is correct when the matched prediction carries the true number.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from toothseg.ct.phantom import Phantom


def dice(a: np.ndarray, b: np.ndarray) -> float:
    """Dice of two boolean arrays of one shape (1.0 when both are empty)."""
    s = int(a.sum()) + int(b.sum())
    return 1.0 if s == 0 else 2.0 * int((a & b).sum()) / s


def score_teeth(
    pred_fdi: np.ndarray,
    truth_fdi: np.ndarray,
    pred_info: dict[int, dict[str, Any]],
    truth_info: dict[int, dict[str, Any]],
) -> dict[str, Any]:
    """Per-tooth scores.

    Parameters
    ----------
    pred_fdi, truth_fdi : (I, J, K) int FDI label volumes (0 = background).
    pred_info, truth_info : FDI -> {"root_length_mm": float, ...}.

    Returns
    -------
    dict with ``per_tooth`` (fdi -> dice, found, pred_fdi, root_length_error_mm),
    ``mean_dice``, ``min_dice``, ``found_fraction``, ``merged_pairs``, ``fdi_accuracy``,
    ``root_length_mae_mm``, ``root_length_max_mm``, ``union_dice``.
    """
    t = truth_fdi.ravel()
    p = pred_fdi.ravel()
    both = (t > 0) | (p > 0)
    tt, pp = t[both].astype(np.int64), p[both].astype(np.int64)
    pairs, counts = np.unique(tt * 1000 + pp, return_counts=True)
    ti, pi = pairs // 1000, pairs % 1000
    t_size = {int(c): int(n) for c, n in zip(*np.unique(t[t > 0], return_counts=True), strict=True)}
    p_size = {int(c): int(n) for c, n in zip(*np.unique(p[p > 0], return_counts=True), strict=True)}
    per: dict[int, dict[str, Any]] = {}
    match: dict[int, int] = {}
    for code in sorted(t_size):
        sel = (ti == code) & (pi > 0)
        if not sel.any():
            per[code] = {"dice": 0.0, "found": False, "pred_fdi": 0}
            continue
        k = int(np.argmax(counts[sel]))
        pc, inter = int(pi[sel][k]), int(counts[sel][k])
        d = 2.0 * inter / (t_size[code] + p_size[pc])
        match[code] = pc
        per[code] = {"dice": d, "found": d >= 0.5, "pred_fdi": pc, "overlap": inter}
    merged = []
    codes = sorted(match)
    for i, a in enumerate(codes):
        for b in codes[i + 1 :]:
            if match[a] == match[b] and match[a] > 0:
                pc = match[a]
                if per[a]["overlap"] >= 0.2 * p_size[pc] and per[b]["overlap"] >= 0.2 * p_size[pc]:
                    merged.append((a, b))
    errs = []
    for code, row in per.items():
        pc = row["pred_fdi"]
        if row["found"] and pc in pred_info and code in truth_info:
            e = pred_info[pc]["root_length_mm"] - truth_info[code]["root_length_mm"]
            row["root_length_error_mm"] = float(e)
            errs.append(abs(e))
    dices = [r["dice"] for r in per.values()]
    n = max(len(per), 1)
    return {
        "per_tooth": per,
        "mean_dice": float(np.mean(dices)) if dices else 0.0,
        "min_dice": float(np.min(dices)) if dices else 0.0,
        "found_fraction": sum(r["found"] for r in per.values()) / n,
        "merged_pairs": merged,
        "fdi_accuracy": sum(r["found"] and r["pred_fdi"] == c for c, r in per.items()) / n,
        "root_length_mae_mm": float(np.mean(errs)) if errs else float("nan"),
        "root_length_max_mm": float(np.max(errs)) if errs else float("nan"),
        "union_dice": dice(truth_fdi > 0, pred_fdi > 0),
        "n_true": len(per),
        "n_pred": len(p_size),
    }


def score_phantom(result: Any, phantom: Phantom) -> dict[str, Any]:
    """:func:`score_teeth` of a :class:`~toothseg.ct.pipeline.CTResult` on a phantom."""
    pred = result.fdi_volume()
    pinfo = {
        t.fdi: {"root_length_mm": t.root_length_mm, "crown_height_mm": t.crown_height_mm}
        for t in result.teeth
    }
    tinfo = {
        c: {"root_length_mm": t.root_length_mm, "crown_height_mm": t.crown_height_mm}
        for c, t in phantom.teeth.items()
    }
    return score_teeth(pred, phantom.labels, pinfo, tinfo)
