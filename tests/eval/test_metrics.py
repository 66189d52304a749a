"""Tests of toothseg.eval.metrics against analytic truth."""

from __future__ import annotations

import numpy as np
import pytest
from meshes import grid_faces

from toothseg.errors import ToothSegError
from toothseg.eval.boundary import cut_edges, dcd
from toothseg.eval.metrics import (
    area_accuracy,
    evaluate_labels,
    match_instances,
    teeth3ds_scores,
    tooth_iou,
)
from toothseg.geometry.labels import face_labels_from_vertex_labels


def strip(nx: int = 40, ny: int = 10, h: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    """Flat strip [0, nx*h] x [0, ny*h] triangulated on a regular grid of step h."""
    xs, ys = np.meshgrid(np.arange(nx + 1) * h, np.arange(ny + 1) * h, indexing="ij")
    v = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], axis=1)
    return v, grid_faces(nx, ny)


def cut_at(v: np.ndarray, f: np.ndarray, x0: float, label: int = 11) -> np.ndarray:
    cx = v[f].mean(axis=1)[:, 0]
    return np.where(cx < x0, label, 0).astype(np.int32)


def test_face_majority_and_all_different_rule() -> None:
    f = np.array([[0, 1, 2], [0, 1, 3], [2, 3, 4], [4, 0, 1]])
    lab = np.array([0, 11, 11, 12, 0])
    out = face_labels_from_vertex_labels(f, lab)
    # [0,11,11] -> 11; [0,11,12] all differ -> first non-gum = 11; [11,12,0] -> 11; [0,0,11] -> 0
    assert out.tolist() == [11, 11, 11, 0]
    assert out.dtype == np.int32


def test_identical_labels_are_perfect() -> None:
    v, f = strip()
    fl = cut_at(v, f, 5.0)
    assert area_accuracy(v, f, fl, fl) == 1.0
    assert dcd(v, f, fl, fl) == pytest.approx(0.0, abs=1e-12)


def test_shifted_cut_gives_known_dcd_and_accuracy() -> None:
    v, f = strip(nx=40, ny=10, h=0.25)  # 10 mm x 2.5 mm
    t = cut_at(v, f, 4.0)
    p = cut_at(v, f, 5.0)  # cut shifted by d = 1 mm
    mean, tp, pt = dcd(v, f, t, p, directions=True)
    assert tp == pytest.approx(1.0, abs=1e-9)
    assert pt == pytest.approx(1.0, abs=1e-9)
    assert mean == pytest.approx(1.0, abs=1e-9)
    # wrong area = 1 mm x 2.5 mm out of 10 x 2.5
    assert area_accuracy(v, f, t, p) == pytest.approx(0.9)


def test_dcd_of_partial_overlap_is_directional() -> None:
    v, f = strip(nx=40, ny=10, h=0.25)
    t = cut_at(v, f, 4.0)
    p = t.copy()
    cx = v[f].mean(axis=1)[:, 0]
    p[(cx > 7.0)] = 12  # an extra cut at x = 7 in the prediction only
    _, tp, pt = dcd(v, f, t, p, directions=True)
    assert tp == pytest.approx(0.0, abs=1e-12)  # every true cut point lies on a predicted cut
    assert pt == pytest.approx(1.5, abs=1e-9)  # half the predicted cut is 3 mm away


def test_dcd_edge_cases() -> None:
    v, f = strip(nx=8, ny=2)
    zero = np.zeros(len(f), np.int32)
    assert dcd(v, f, zero, zero) == 0.0
    assert dcd(v, f, zero, cut_at(v, f, 1.0)) == float("inf")


def test_vertex_labels_are_converted_and_ambiguity_is_refused() -> None:
    v, f = strip()
    vl = np.where(v[:, 0] < 5.0, 11, 0)
    fl = face_labels_from_vertex_labels(f, vl)
    assert area_accuracy(v, f, fl, vl) == 1.0
    # a mesh whose vertex count equals its face count cannot be auto-detected
    v2 = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], float)
    f2 = np.array([[0, 1, 2], [1, 3, 2], [0, 2, 3], [0, 1, 3]])
    with pytest.raises(ToothSegError):
        area_accuracy(v2, f2, np.zeros(4, int), np.zeros(4, int))
    assert (
        area_accuracy(v2, f2, np.zeros(4, int), np.zeros(4, int), true_on="faces", pred_on="faces")
        == 1.0
    )


def test_cut_edges_of_strip() -> None:
    v, f = strip(nx=4, ny=3, h=1.0)
    ce = cut_edges(f, cut_at(v, f, 2.0))
    assert len(ce) == 3
    assert np.allclose(v[ce][:, :, 0], 2.0)


def test_match_instances_ignores_ids() -> None:
    t = np.array([0, 1, 1, 1, 2, 2, 0, 3, 3])
    p = np.array([0, 7, 7, 7, 9, 9, 0, 4, 4])
    ids, pids, matched, iou = match_instances(t, p)
    assert ids.tolist() == [1, 2, 3]
    assert pids[matched].tolist() == [7, 9, 4]
    assert np.allclose(iou, 1.0)


def jaw_like(nx: int = 60, ny: int = 10) -> tuple[np.ndarray, np.ndarray, dict]:
    """A strip with three 'teeth' in x-bands and gum around, as a Teeth3DS dict."""
    v, f = strip(nx=nx, ny=ny, h=0.25)
    x, y = v[:, 0], v[:, 1]
    lab = np.zeros(len(v), np.int64)
    inst = np.zeros(len(v), np.int64)
    for k, (x0, fdi) in enumerate([(1.0, 31), (6.0, 32), (11.0, 33)], start=1):
        sel = (x > x0) & (x < x0 + 3.0) & (y > 0.6) & (y < 2.0)
        lab[sel], inst[sel] = fdi, k
    truth = {
        "labels": lab,
        "instances": inst,
        "face_labels": face_labels_from_vertex_labels(f, lab),
    }
    return v, f, truth


def test_evaluate_identical_is_perfect() -> None:
    v, f, truth = jaw_like()
    res = evaluate_labels(v, f, truth, truth)
    for k in ("accuracy", "mean_iou", "teeth_found_iou50", "fdi_correct", "TSA", "TLA", "TIR"):
        assert res[k] == pytest.approx(1.0), k
    assert res["dcd_mm"] == pytest.approx(0.0, abs=1e-12)
    assert res["iou"] == {31: 1.0, 32: 1.0, 33: 1.0}


def test_permuted_instance_ids_give_same_scores() -> None:
    v, f, truth = jaw_like()
    perm = np.array([0, 3, 1, 2])
    pred = {"labels": truth["labels"], "instances": perm[truth["instances"]]}
    a = evaluate_labels(v, f, truth, truth)
    b = evaluate_labels(v, f, truth, pred)
    assert a == b


def test_swapped_fdi_changes_identification_only() -> None:
    v, f, truth = jaw_like()
    lab = truth["labels"].copy()
    lab[truth["labels"] == 31], lab[truth["labels"] == 32] = 32, 31
    pred = {"labels": lab, "instances": truth["instances"]}
    res = evaluate_labels(v, f, truth, pred)
    assert res["teeth_found_iou50"] == 1.0
    assert res["mean_iou"] == pytest.approx(1.0)
    assert res["fdi_correct"] == pytest.approx(1 / 3)
    assert res["TIR"] == pytest.approx(1 / 3)
    assert res["TSA"] == 1.0 and res["TLA"] == pytest.approx(1.0)
    assert res["accuracy"] < 1.0  # Eq. 14 compares FDI labels
    assert res["accuracy_instances"] == pytest.approx(1.0)  # the regions are right


def test_teeth3ds_official_quirks() -> None:
    v, f, truth = jaw_like()
    lab, inst = truth["labels"], truth["instances"]
    # a missed tooth: penalty 5 * ||size|| for it, TIR over matched pairs only
    p_inst = inst.copy()
    p_lab = lab.copy()
    p_inst[inst == 3] = 0
    p_lab[inst == 3] = 0
    s = teeth3ds_scores(v, lab, p_lab, inst, p_inst)
    sel = inst == 3
    c = v[sel].mean(axis=0)
    size = np.sqrt(np.sum((c - v[sel]) ** 2, axis=0))
    assert s["TLA"] == pytest.approx(np.exp(-(5 * np.linalg.norm(size)) / 3))
    assert s["TIR"] == 1.0
    assert s["TSA"] == pytest.approx(np.mean((inst != 0) == (p_inst != 0)))
    # an instance with two labels becomes gum
    p_lab2 = lab.copy()
    first = np.flatnonzero(inst == 1)[0]
    p_lab2[first] = 99
    s2 = teeth3ds_scores(v, lab, p_lab2, inst, inst)
    assert s2["TSA"] == pytest.approx(np.mean((inst != 0) == ~np.isin(inst, [0, 1])))
    # no predicted tooth at all
    z = np.zeros_like(inst)
    s3 = teeth3ds_scores(v, lab, z, inst, z)
    assert s3["TIR"] == 0.0 and s3["TLA"] < 1e-3


def test_tooth_iou_half_overlap() -> None:
    t = np.array([1, 1, 1, 1, 0, 0, 0, 0])
    p = np.array([0, 0, 1, 1, 1, 1, 0, 0])
    assert tooth_iou(t * 11, p * 11) == {11: pytest.approx(2 / 6)}
    w = np.array([1, 1, 1, 1, 1, 1, 0, 0], float)
    assert tooth_iou(t * 11, p * 21, weights=w) == {11: pytest.approx(2 / 6)}


def test_bad_shapes_raise() -> None:
    v, f = strip(nx=4, ny=2)
    with pytest.raises(ToothSegError):
        area_accuracy(v, f, np.zeros(3, int), np.zeros(len(f), int))
    with pytest.raises(ToothSegError):
        evaluate_labels(v, f, {"instances": np.zeros(len(v))}, {"labels": np.zeros(len(v))})
