"""Evaluation measures of a tooth segmentation.

* :func:`face_labels_from_vertex_labels` -- paper 000 §4.2 vertex-to-face majority vote.
* :func:`area_accuracy` -- paper 000 Eq. 14, fraction of the surface area whose face label
  is correct.
* :func:`dcd` -- Directional Cut Discrepancy (Chen, Golovinskiy & Funkhouser 2009, "A
  Benchmark for 3D Mesh Segmentation"), in millimetres, symmetrised; with
  :func:`cut_edges`, in :mod:`toothseg.eval.boundary` (re-exported here).
* :func:`tooth_iou` -- per-tooth IoU after label-independent instance matching.
* :func:`teeth3ds_scores` -- TSA / TLA / TIR exactly as the official 3DTeethSeg22
  challenge evaluation computes them.
* :func:`evaluate_labels` -- all of the above from two Teeth3DS-style label dicts.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from toothseg.errors import InvalidMeshError, ToothSegError
from toothseg.eval.boundary import _dcd_all, cut_edges, dcd
from toothseg.eval.inputs import _as_face_labels, _check_labels, _check_mesh
from toothseg.geometry.labels import face_labels_from_vertex_labels
from toothseg.geometry.topology import face_areas

__all__ = [
    "area_accuracy",
    "cut_edges",
    "dcd",
    "match_instances",
    "tooth_iou",
    "teeth3ds_scores",
    "evaluate_labels",
]


# --------------------------------------------------------------------------- basics


def area_accuracy(
    vertices: np.ndarray,
    faces: np.ndarray,
    true_labels: np.ndarray,
    pred_labels: np.ndarray,
    *,
    true_on: str = "auto",
    pred_on: str = "auto",
) -> float:
    """Area-weighted fraction of correctly labelled faces, paper 000 Eq. 14.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    true_labels : (m,) or (n,) int
        Ground truth per face (preferred; e.g. Teeth3DS ``face_labels``) or per vertex
        (converted with :func:`face_labels_from_vertex_labels`).
    pred_labels : (m,) or (n,) int
        Prediction per face or per vertex.
    true_on, pred_on : {"auto", "faces", "vertices"}
        What the label arrays are given on; "auto" decides by length and raises
        when ``n == m``.

    Returns
    -------
    float in [0, 1]
    """
    v, f = _check_mesh(vertices, faces)
    t = _as_face_labels(f, v.shape[0], true_labels, "true_labels", true_on)
    p = _as_face_labels(f, v.shape[0], pred_labels, "pred_labels", pred_on)
    area = face_areas(v, f)
    total = area.sum()
    if total <= 0:
        raise InvalidMeshError("the mesh has zero total area")
    return float(area[t == p].sum() / total)


# --------------------------------------------------------------------------- instances


def match_instances(
    true_inst: np.ndarray, pred_inst: np.ndarray, weights: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Match predicted to true instances by maximal total IoU (Hungarian algorithm).

    The matching uses only the overlap of the regions, never the id values, so any
    permutation of the predicted ids gives the same result.  0 is background in both.

    Parameters
    ----------
    true_inst, pred_inst : (k,) int
        Instance id per element (vertex or face).
    weights : (k,) float64, optional
        Element weights (face areas); uniform if omitted.

    Returns
    -------
    true_ids : (a,) int64
        The non-zero true ids, sorted.
    pred_ids : (b,) int64
        The non-zero predicted ids, sorted.
    matched : (a,) int64
        Index into ``pred_ids`` of the match of each true id, -1 if unmatched (or if
        the best available match has zero overlap).
    iou : (a,) float64
        IoU of each true id with its match (0 when unmatched).
    """
    t = np.asarray(true_inst, dtype=np.int64)
    p = np.asarray(pred_inst, dtype=np.int64)
    if t.shape != p.shape or t.ndim != 1:
        raise ToothSegError(
            f"instance arrays must be 1-D of equal length, got {t.shape} and {p.shape}"
        )
    w = np.ones(t.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != t.shape:
        raise ToothSegError(f"weights must have shape {t.shape}, got {w.shape}")
    true_ids = np.unique(t[t != 0])
    pred_ids = np.unique(p[p != 0])
    a, b = len(true_ids), len(pred_ids)
    matched = np.full(a, -1, np.int64)
    iou = np.zeros(a)
    if a == 0 or b == 0:
        return true_ids, pred_ids, matched, iou
    ti = np.searchsorted(true_ids, t)
    pi = np.searchsorted(pred_ids, p)
    tv, pv = t != 0, p != 0
    size_t = np.bincount(ti[tv], weights=w[tv], minlength=a)
    size_p = np.bincount(pi[pv], weights=w[pv], minlength=b)
    both = tv & pv
    inter = np.bincount(ti[both] * b + pi[both], weights=w[both], minlength=a * b).reshape(a, b)
    union = size_t[:, None] + size_p[None, :] - inter
    mat = np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)
    rows, cols = linear_sum_assignment(mat, maximize=True)
    ok = mat[rows, cols] > 0
    matched[rows[ok]] = cols[ok]
    iou[rows[ok]] = mat[rows[ok], cols[ok]]
    return true_ids, pred_ids, matched, iou


def _majority_label_of(
    inst: np.ndarray, labels: np.ndarray, ids: np.ndarray, w: np.ndarray
) -> np.ndarray:
    """Most common (weighted) label inside each instance id."""
    out = np.zeros(len(ids), np.int64)
    if len(ids) == 0:
        return out
    sel = inst != 0
    ii = np.searchsorted(ids, inst[sel])
    lab_u, li = np.unique(labels[sel], return_inverse=True)
    cnt = np.bincount(ii * len(lab_u) + li, weights=w[sel], minlength=len(ids) * len(lab_u))
    out[:] = lab_u[cnt.reshape(len(ids), len(lab_u)).argmax(axis=1)]
    return out


def tooth_iou(
    true_labels: np.ndarray,
    pred_labels: np.ndarray,
    *,
    true_instances: np.ndarray | None = None,
    pred_instances: np.ndarray | None = None,
    weights: np.ndarray | None = None,
) -> dict[int, float]:
    """IoU of every ground-truth tooth with the predicted tooth matched to it.

    Teeth are matched by overlap (:func:`match_instances`), not by label, so a wrong
    FDI number does not change the IoU (it is reported by ``fdi_correct`` /
    ``TIR`` instead).  Regions are the instances when given, else the labels.

    Parameters
    ----------
    true_labels, pred_labels : (k,) int
        FDI label per element (vertex or face), 0 = gum.
    true_instances, pred_instances : (k,) int, optional
    weights : (k,) float64, optional
        Face areas for area-weighted IoU; uniform if omitted.

    Returns
    -------
    dict of int to float
        ``{fdi of the true tooth: IoU}``, 0.0 for a tooth with no overlapping prediction.
    """
    tl = np.asarray(true_labels, dtype=np.int64)
    ti = tl if true_instances is None else np.asarray(true_instances, dtype=np.int64)
    pi = np.asarray(pred_labels if pred_instances is None else pred_instances, dtype=np.int64)
    if not (tl.shape == ti.shape == pi.shape == np.shape(pred_labels)):
        raise ToothSegError("label and instance arrays must all have the same shape")
    w = np.ones(tl.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64)
    true_ids, _, _, iou = match_instances(ti, pi, w)
    fdi = _majority_label_of(ti, tl, true_ids, w)
    out: dict[int, float] = {}
    for f_, v_ in zip(fdi.tolist(), iou.tolist(), strict=True):
        out[int(f_)] = max(out.get(int(f_), 0.0), float(v_))
    return out


# --------------------------------------------------------------------------- Teeth3DS


def teeth3ds_scores(
    vertices: np.ndarray,
    true_labels: np.ndarray,
    pred_labels: np.ndarray,
    true_instances: np.ndarray,
    pred_instances: np.ndarray,
) -> dict[str, float]:
    """TSA, TLA and TIR of one jaw, as the official 3DTeethSeg22 evaluation computes them.

    Re-implementation (not a copy) of ``calculate_metrics`` in
    https://github.com/abenhamadou/3DTeethSeg22_challenge/blob/main/evaluation/evaluation.py
    (commit fd3bbdb), per-vertex:

    * a predicted instance whose vertices carry more than one label is set to gum;
    * GT tooth centroid = mean of its vertices, "tooth size" = the **3-vector**
      ``sqrt(sum((x - c)**2, axis=0))`` (per axis, not divided by the count);
    * predicted instances are matched to GT instances by the Hungarian algorithm on the
      Euclidean distance between centroids (so ids never matter);
    * ``TLA = exp(-mean_gt d)`` with ``d = ||(c_gt - c_pred) / size||`` for a matched
      GT tooth and ``5 * ||size||`` for an unmatched one;
    * ``TSA`` = ``f1_score(gt != 0, pred != 0, average="micro")``; micro-F1 over both
      classes equals the vertex accuracy of tooth-vs-gum, which is what is computed;
    * ``TIR`` = matched GT teeth with ``d < 0.5`` and equal label, divided by the number
      of matched pairs.

    Where the official code would crash (no predicted tooth) we return TLA computed
    with the unmatched penalty for every tooth and TIR = 0; with no GT tooth TLA and
    TIR are 1.0 if no tooth is predicted either, else 0.0.

    Parameters
    ----------
    vertices : (n, 3) float64
    true_labels, pred_labels : (n,) int
        FDI label per vertex.
    true_instances, pred_instances : (n,) int
        Instance id per vertex, 0 = gum.

    Returns
    -------
    dict with float ``TSA``, ``TLA``, ``TIR``.
    """
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise InvalidMeshError(f"vertices must have shape (n, 3), got {v.shape}")
    n = v.shape[0]
    tl = _check_labels(true_labels, n, "true_labels")
    pl = _check_labels(pred_labels, n, "pred_labels").copy()
    ti = _check_labels(true_instances, n, "true_instances")
    pi = _check_labels(pred_instances, n, "pred_instances").copy()

    # predicted instances with more than one label become gingiva
    pred_ids = np.unique(pi[pi != 0])
    pred_c, pred_lab = [], []
    for pid in pred_ids.tolist():
        sel = pi == pid
        labs = np.unique(pl[sel])
        if len(labs) == 1:
            pred_c.append(v[sel].mean(axis=0))
            pred_lab.append(int(labs[0]))
        else:
            pl[sel] = 0
            pi[sel] = 0

    gt_c, gt_size, gt_lab = [], [], []
    for gid in np.unique(ti[ti != 0]).tolist():
        sel = ti == gid
        c = v[sel].mean(axis=0)
        gt_c.append(c)
        gt_size.append(np.sqrt(np.sum((c - v[sel]) ** 2, axis=0)))
        labs = np.unique(tl[sel])
        if len(labs) != 1:
            raise ToothSegError(
                f"ground-truth instance {gid} carries several labels {labs.tolist()}"
            )
        gt_lab.append(int(labs[0]))

    tsa = float(np.mean((ti != 0) == (pi != 0)))
    if not gt_c:
        ok = 1.0 if not pred_c else 0.0
        return {"TSA": tsa, "TLA": ok, "TIR": ok}
    gc, gs = np.asarray(gt_c), np.asarray(gt_size)
    gs = np.where(gs > 0, gs, 1e-12)
    per_gt = 5.0 * np.linalg.norm(gs, axis=1)
    if not pred_c:
        return {"TSA": tsa, "TLA": float(np.exp(-per_gt.mean())), "TIR": 0.0}
    pc = np.asarray(pred_c)
    dist = np.linalg.norm(gc[:, None, :] - pc[None, :, :], axis=2)
    rows, cols = linear_sum_assignment(dist)
    nd = np.linalg.norm((gc[rows] - pc[cols]) / gs[rows], axis=1)
    per_gt[rows] = nd
    tla = float(np.exp(-per_gt.mean()))
    same = np.asarray(gt_lab)[rows] == np.asarray(pred_lab)[cols]
    tir = float(np.sum((nd < 0.5) & same) / len(rows))
    return {"TSA": tsa, "TLA": tla, "TIR": tir}


# --------------------------------------------------------------------------- all together


def _face_instances(
    faces: np.ndarray, inst_v: np.ndarray, face_lab: np.ndarray, lab_v: np.ndarray
) -> np.ndarray:
    """Face instance ids consistent with the given face labels.

    A face takes the majority instance of its vertices when that instance carries the
    face's label; otherwise (and for faces whose label was given separately) the
    instance most associated with the face label; gum faces get 0.
    """
    fi = face_labels_from_vertex_labels(faces, inst_v).astype(np.int64)
    ids = np.unique(inst_v[inst_v != 0])
    if len(ids) == 0:
        return np.zeros(len(face_lab), np.int64)
    w = np.ones(len(inst_v))
    lab_of_id = _majority_label_of(inst_v, lab_v, ids, w)
    # label -> its largest instance
    sizes = np.bincount(np.searchsorted(ids, inst_v[inst_v != 0]), minlength=len(ids))
    order = np.argsort(sizes, kind="stable")  # later (larger) wins in the dict
    lab_to_inst = {int(lab_of_id[k]): int(ids[k]) for k in order.tolist()}
    pos = np.searchsorted(ids, fi)
    pos_c = np.clip(pos, 0, len(ids) - 1)
    fi_lab = np.where((fi != 0) & (ids[pos_c] == fi), lab_of_id[pos_c], -1)
    bad = fi_lab != face_lab
    if np.any(bad):
        fb = face_lab[bad]
        fi[bad] = np.array(
            [lab_to_inst.get(int(x), 0) if x != 0 else 0 for x in np.unique(fb)], np.int64
        )[np.searchsorted(np.unique(fb), fb)]
    return fi


def evaluate_labels(
    vertices: np.ndarray,
    faces: np.ndarray,
    truth: Mapping[str, Any],
    pred: Mapping[str, Any],
) -> dict[str, Any]:
    """Every measure of one scan from two Teeth3DS-style dicts.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    truth, pred : mapping
        ``labels`` (n,) FDI per vertex and ``instances`` (n,) per vertex (optional in
        ``pred``: derived from the labels), ``face_labels`` (m,) optional (else the
        vertex majority vote).

    Returns
    -------
    dict
        ``accuracy`` (Eq. 14, faces, area-weighted), ``dcd_mm``, ``iou`` (dict FDI ->
        IoU, area-weighted on faces, overlap-matched), ``mean_iou``,
        ``teeth_found_iou50`` (fraction of GT teeth whose match has IoU > 0.5),
        ``fdi_correct`` (fraction of those whose predicted FDI equals the GT FDI),
        ``TSA``, ``TLA``, ``TIR`` (:func:`teeth3ds_scores`), ``n_true_teeth``,
        ``n_pred_teeth``.
    """
    v, f = _check_mesh(vertices, faces)
    n, m = v.shape[0], f.shape[0]
    for name, d in (("truth", truth), ("pred", pred)):
        if "labels" not in d:
            raise ToothSegError(f"{name} has no 'labels'")
    tl = _check_labels(truth["labels"], n, "truth['labels']")
    pl = _check_labels(pred["labels"], n, "pred['labels']")
    ti = _check_labels(truth["instances"], n, "truth['instances']") if "instances" in truth else tl
    pi = _check_labels(pred["instances"], n, "pred['instances']") if "instances" in pred else pl

    tf = (
        _check_labels(truth["face_labels"], m, "truth['face_labels']")
        if truth.get("face_labels") is not None
        else face_labels_from_vertex_labels(f, tl).astype(np.int64)
    )
    pf = (
        _check_labels(pred["face_labels"], m, "pred['face_labels']")
        if pred.get("face_labels") is not None
        else face_labels_from_vertex_labels(f, pl).astype(np.int64)
    )
    area = face_areas(v, f)
    acc = area_accuracy(v, f, tf, pf, true_on="faces", pred_on="faces")
    dcd_mm, _, _ = _dcd_all(v, f, tf, pf, 0.05)

    tfi = _face_instances(f, ti, tf, tl)
    pfi = _face_instances(f, pi, pf, pl)
    true_ids, pred_ids, matched, iou = match_instances(tfi, pfi, area)
    t_fdi = _majority_label_of(tfi, tf, true_ids, area)
    p_fdi = _majority_label_of(pfi, pf, pred_ids, area)
    iou_d: dict[int, float] = {}
    for fd, val in zip(t_fdi.tolist(), iou.tolist(), strict=True):
        iou_d[int(fd)] = max(iou_d.get(int(fd), 0.0), float(val))
    found = iou > 0.5
    if np.any(found):
        fdi_ok = float(np.mean(p_fdi[matched[found]] == t_fdi[found]))
    else:
        fdi_ok = 0.0
    # segmentation accuracy independent of the numbering: each predicted tooth takes
    # the label of the true tooth it is matched to (unmatched predicted teeth are wrong)
    remap = np.full(len(pred_ids) + 1, -1, np.int64)
    remap[0] = 0
    has = matched >= 0
    remap[matched[has] + 1] = t_fdi[has]
    pidx = np.where(pfi != 0, np.searchsorted(pred_ids, pfi) + 1, 0)
    acc_inst = area_accuracy(v, f, tf, remap[pidx], true_on="faces", pred_on="faces")
    out: dict[str, Any] = {
        "accuracy": acc,
        "accuracy_instances": acc_inst,
        "dcd_mm": float(dcd_mm),
        "iou": iou_d,
        "mean_iou": float(iou.mean()) if len(iou) else 1.0,
        "teeth_found_iou50": float(found.mean()) if len(found) else 1.0,
        "fdi_correct": fdi_ok if len(found) else 1.0,
        "n_true_teeth": len(true_ids),
        "n_pred_teeth": len(pred_ids),
    }
    out.update(teeth3ds_scores(v, tl, pl, ti, pi))
    return out
