"""Tests of the learned FDI numbering (toothseg.auto.fdi_model) and the client hints."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from toothseg.auto.fdi import assign_fdi_details, validate_hints
from toothseg.auto.fdi_model import (
    FEATURE_NAMES,
    N_LABEL,
    context_features,
    default_classifier,
    hint_prior,
    ordered_assignment,
    side_pos_label,
    tooth_descriptors,
)
from toothseg.errors import HintError
from toothseg.eval.synthetic import make_jaw


def _brute(logp: np.ndarray, drop: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Marginals, best labelling and its probability by enumerating every ordered labelling."""
    t = len(logp)
    ld = np.log(drop)
    best, best_lab, z = -np.inf, None, 0.0
    marg = np.zeros((t, N_LABEL + 1))
    for lab in itertools.product(range(-1, N_LABEL), repeat=t):
        kept = [x for x in lab if x >= 0]
        if any(b <= a for a, b in itertools.pairwise(kept)):
            continue
        s = sum(ld if x < 0 else logp[i, x] for i, x in enumerate(lab))
        p = np.exp(s)
        z += p
        for i, x in enumerate(lab):
            marg[i, x if x >= 0 else N_LABEL] += p
        if s > best:
            best, best_lab = s, np.array(lab)
    return marg / z, best_lab, float(np.exp(best) / z)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_forward_backward_matches_enumeration(seed: int) -> None:
    rng = np.random.default_rng(seed)
    logp = np.log(rng.dirichlet(np.ones(N_LABEL) * 0.3, size=3))
    res = ordered_assignment(logp, drop_prob=0.05)
    marg, lab, joint = _brute(logp, 0.05)
    np.testing.assert_allclose(res.marginals, marg, atol=1e-9)
    np.testing.assert_array_equal(res.labels, lab)
    assert res.joint == pytest.approx(joint, rel=1e-9)
    np.testing.assert_allclose(res.marginals.sum(axis=1), 1.0, atol=1e-9)


def test_order_is_kept_and_runner_up_is_the_next_label() -> None:
    # three teeth that all prefer label 8 (+x side, position 1): order forces 8, 9, 10
    logp = np.full((3, N_LABEL), np.log(1e-3))
    logp[:, 8] = np.log(0.9)
    logp[1, 9] = np.log(0.05)
    logp[2, 10] = np.log(0.05)
    res = ordered_assignment(logp)
    kept = res.labels[res.labels >= 0]
    assert np.all(np.diff(kept) > 0)
    assert res.labels[0] == 8
    assert 0.0 <= res.confidence.min() and res.confidence.max() <= 1.0
    assert np.all(res.runner_up != res.labels)


def test_hint_prior_excludes_a_label() -> None:
    logp = np.log(np.full((1, N_LABEL), 1.0 / N_LABEL))
    logp[0, side_pos_label(1, 6)] = np.log(0.9)
    free = ordered_assignment(logp)
    assert free.labels[0] == side_pos_label(1, 6)
    hinted = ordered_assignment(logp, hint_prior({(1, 6)}, None))
    assert hinted.labels[0] != side_pos_label(1, 6)
    mixed = hint_prior(set(), "mixed")
    assert mixed[side_pos_label(-1, 7)] < 0 and mixed[side_pos_label(1, 6)] == 0


def test_validate_hints() -> None:
    assert validate_hints("18, 28", "Mixed") == (frozenset({18, 28}), "mixed")
    assert validate_hints([47], None) == (frozenset({47}), None)
    assert validate_hints(None, "") == (frozenset(), None)
    for bad in ("19", "55", "x", [0]):
        with pytest.raises(HintError):
            validate_hints(bad, None)
    with pytest.raises(HintError, match="dentition"):
        validate_hints(None, "adult")


def test_descriptors_are_pose_and_resolution_invariant() -> None:
    from toothseg.auto.fdi import occlusal_and_anterior

    j = make_jaw("lower", n_faces=12000, seed=3, rotate=False)
    ids = np.unique(j.instances[j.instances > 0])
    fr = occlusal_and_anterior(j.mesh.vertices, j.mesh.faces, j.instances)
    d0 = tooth_descriptors(j.mesh.vertices, j.mesh.faces, j.instances, fr, ids)
    rot = Rotation.random(random_state=4).as_matrix()
    v1 = j.mesh.vertices @ rot.T + 20.0
    fr1 = occlusal_and_anterior(v1, j.mesh.faces, j.instances)
    d1 = tooth_descriptors(v1, j.mesh.faces, j.instances, fr1, ids)
    # the side (+x) may flip with the pose: compare |s| and the other columns
    np.testing.assert_allclose(np.abs(d1[:, 0]), np.abs(d0[:, 0]), atol=0.05)
    np.testing.assert_allclose(d1[:, 1:], d0[:, 1:], atol=0.05)
    # the same surface at 4x the faces (midpoint subdivision; a midpoint between two teeth
    # or a tooth and the gum is gum): the descriptors are in mm, not in vertices
    import trimesh

    i0 = j.instances.astype(float)
    vs, fs, attr = trimesh.remesh.subdivide(
        j.mesh.vertices, j.mesh.faces, vertex_attributes={"i": i0, "i2": i0 * i0}
    )
    same = np.abs(attr["i2"] - attr["i"] ** 2) < 1e-6  # both ends of the edge carry one label
    ins = np.where(same, np.round(attr["i"]), 0).astype(np.int64)
    # (in the same arch frame: the frame's own centroids are vertex means, which the
    # pipeline keeps at one density by numbering fine scans on a 0.8 mm proxy)
    df = tooth_descriptors(vs, fs, ins, fr, ids)
    # the subdivided labels shrink every tooth by up to half an edge on each side
    e = j.mesh.vertices[j.mesh.faces[:, [0, 1]]]
    edge = float(np.median(np.linalg.norm(e[:, 0] - e[:, 1], axis=1)))
    np.testing.assert_allclose(np.abs(df[:, 0]), np.abs(d0[:, 0]), atol=0.3)
    np.testing.assert_allclose(df[:, 1:5], d0[:, 1:5], atol=1.5 * edge)
    assert np.median(np.abs(df[:, 1:5] - d0[:, 1:5])) < 0.5 * edge
    f = context_features(d0, 1, upper=False)
    assert f.shape == (len(ids), len(FEATURE_NAMES)) and np.isfinite(f).all()


needs_model = pytest.mark.skipif(
    default_classifier() is None, reason="models/toothseg_fdi.npz not built"
)


@needs_model
@pytest.mark.parametrize("which", ["lower", "upper"])
def test_learned_numbering_of_synthetic_jaws_with_confidence(which: str) -> None:
    j = make_jaw(
        which, n_faces=12000, seed=11, crowding=0.3, rotate=True, missing=(), third_molars=False
    )
    truth = {
        int(i): int(np.bincount(j.labels[j.instances == i]).argmax())
        for i in np.unique(j.instances[j.instances > 0])
    }
    d = assign_fdi_details(j.mesh.vertices, j.mesh.faces, j.instances)
    assert d.method == "learned" and d.jaw == which
    assert d.fdi == truth
    assert set(d.confidence) == set(d.fdi)
    assert all(0.0 <= c <= 1.0 for c in d.confidence.values())
    assert 0.0 <= d.numbering_confidence <= min(d.confidence.values()) + 1e-9
    assert all(d.runner_up[i] != d.fdi[i] for i in d.fdi)


@needs_model
def test_missing_teeth_hint_and_contradiction_warning() -> None:
    j = make_jaw(
        "upper", n_faces=12000, seed=12, crowding=0.3, rotate=True, missing=(), third_molars=False
    )
    truth = {
        int(i): int(np.bincount(j.labels[j.instances == i]).argmax())
        for i in np.unique(j.instances[j.instances > 0])
    }
    free = assign_fdi_details(j.mesh.vertices, j.mesh.faces, j.instances)
    # a correct hint: 18 and 28 absent (and a lower code, which is not this jaw's: warned about)
    d = assign_fdi_details(j.mesh.vertices, j.mesh.faces, j.instances, missing_teeth=[18, 28])
    assert d.fdi == truth and d.warnings == []
    d = assign_fdi_details(j.mesh.vertices, j.mesh.faces, j.instances, missing_teeth=[18, 48])
    assert d.fdi == truth and any(
        "48" in w and "not teeth of this upper jaw" in w for w in d.warnings
    )
    # a contradicting hint: 16 is there (confidently), the client says it is missing
    assert free.confidence[[k for k, c in truth.items() if c == 16][0]] >= 0.9
    d = assign_fdi_details(j.mesh.vertices, j.mesh.faces, j.instances, missing_teeth=[16])
    assert 16 not in d.fdi.values()  # honoured
    assert any("16" in w and "absent" in w for w in d.warnings)  # and not silently


@needs_model
def test_mixed_dentition_hint() -> None:
    # six teeth a side: a mixed dentition is numbered 1..6 (what the annotators do), no warning
    j = make_jaw(
        "lower",
        n_faces=12000,
        seed=13,
        crowding=0.3,
        rotate=True,
        missing=(37, 47),
        third_molars=False,
    )
    truth = {
        int(i): int(np.bincount(j.labels[j.instances == i]).argmax())
        for i in np.unique(j.instances[j.instances > 0])
    }
    d = assign_fdi_details(j.mesh.vertices, j.mesh.faces, j.instances, dentition="mixed")
    assert d.fdi == truth and d.warnings == []
    # seven a side cannot be a mixed dentition: numbered in order, with a warning
    j = make_jaw(
        "lower", n_faces=12000, seed=13, crowding=0.3, rotate=True, missing=(), third_molars=False
    )
    truth = {
        int(i): int(np.bincount(j.labels[j.instances == i]).argmax())
        for i in np.unique(j.instances[j.instances > 0])
    }
    d = assign_fdi_details(j.mesh.vertices, j.mesh.faces, j.instances, dentition="mixed")
    assert d.fdi == truth
    assert any("dentition=mixed" in w and "37" in w and "47" in w for w in d.warnings)


def _load(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    import trimesh

    m = trimesh.load(path, process=False)
    lab = np.asarray(json.loads(path.with_suffix(".json").read_text())["labels"], np.int64)
    ids = np.unique(lab[lab > 0])
    inst = np.where(lab > 0, np.searchsorted(ids, lab) + 1, 0)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64), inst, lab


@needs_model
@pytest.mark.real_data
@pytest.mark.parametrize("name", ["017_L", "078_U", "091_L", "009_U"])
def test_real_scan_with_correct_missing_teeth_hint(iosseg_dir: Path, name: str) -> None:
    """Scans numbered wrong without hints: with the absent codes as a hint, every tooth is right,
    any pose.
    """
    from toothseg.auto.fdi import valid_fdi_codes

    v, f, inst, lab = _load(iosseg_dir / f"{name}.ply")
    truth = {int(i): int(np.bincount(lab[inst == i]).argmax()) for i in np.unique(inst[inst > 0])}
    jaw = "upper" if name.endswith("_U") else "lower"
    missing = sorted(valid_fdi_codes(jaw) - set(truth.values()))
    rot = Rotation.random(random_state=5).as_matrix()
    for vv in (v, v @ rot.T - 7.0):
        d = assign_fdi_details(vv, f, inst, missing_teeth=missing)
        assert d.jaw == jaw and d.fdi == truth
        # where the unhinted numbering was confidently otherwise, the hint is still honoured
        # and the disagreement is reported
        assert all("looks like" in w for w in d.warnings)
