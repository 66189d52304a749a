"""Tests of the structured FDI model: learned transitions between consecutive teeth (issue 12)."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from toothseg.auto.fdi_model import (
    N_LABEL,
    PAIR_FEATURE_NAMES,
    ToothClassifier,
    chain_assignment,
    chain_potentials,
    default_classifier,
    hint_prior,
    ordered_assignment,
    pair_features,
    side_pos_label,
    skip_category,
    tooth_descriptors,
)
from toothseg.errors import ModelError
from toothseg.eval.synthetic import make_jaw


def _brute_chain(u, pair, start, end, drop) -> tuple[np.ndarray, np.ndarray, float]:
    """Marginals, best labelling and its probability by enumerating every ordered labelling."""
    t = len(u)
    scores = {}
    for lab in itertools.product(range(-1, N_LABEL), repeat=t):
        kept = [(i, x) for i, x in enumerate(lab) if x >= 0]
        if any(b[1] <= a[1] for a, b in itertools.pairwise(kept)):
            continue
        s = sum(np.log(drop[i]) for i, x in enumerate(lab) if x < 0)
        if kept:
            s += start[kept[0][1]] + end[kept[-1][1]] + sum(u[i, x] for i, x in kept)
            s += sum(pair[a[0], b[0], a[1], b[1]] for a, b in itertools.pairwise(kept))
        scores[lab] = s
    labs = list(scores)
    sc = np.array([scores[k] for k in labs])
    p = np.exp(sc - np.logaddexp.reduce(sc))
    marg = np.zeros((t, N_LABEL + 1))
    for lab, pp in zip(labs, p, strict=True):
        for i, x in enumerate(lab):
            marg[i, x if x >= 0 else N_LABEL] += pp
    k = int(np.argmax(sc))
    return marg, np.array(labs[k]), float(p[k])


@pytest.mark.parametrize("seed", [0, 1])
def test_chain_forward_backward_matches_enumeration(seed: int) -> None:
    rng = np.random.default_rng(seed)
    t = 3
    u = rng.normal(size=(t, N_LABEL)) * 2.0
    pair = np.where(skip_category() >= 0, rng.normal(size=(t, t, N_LABEL, N_LABEL)), -np.inf)
    start, end = rng.normal(size=N_LABEL), rng.normal(size=N_LABEL)
    drop = np.array([0.05, 0.3, 0.01])
    prior = hint_prior({(1, 2)}, None)
    res = chain_assignment(u, pair, start, end, prior, drop)
    marg, lab, joint = _brute_chain(u + prior[None, :], pair, start, end, drop)
    np.testing.assert_allclose(res.marginals, marg, atol=1e-9)
    np.testing.assert_array_equal(res.labels, lab)
    assert res.joint == pytest.approx(joint, rel=1e-9)
    assert side_pos_label(1, 2) not in res.labels.tolist()  # excluded by the hint
    np.testing.assert_allclose(res.marginals.sum(axis=1), 1.0, atol=1e-9)


def test_chain_without_transitions_is_the_independent_model() -> None:
    rng = np.random.default_rng(5)
    logp = np.log(rng.dirichlet(np.ones(N_LABEL) * 0.3, size=5))
    zero_pair = np.where(skip_category() >= 0, 0.0, -np.inf)[None, None].repeat(5, 0).repeat(5, 1)
    a = ordered_assignment(logp, drop_prob=0.02)
    b = chain_assignment(logp, zero_pair, np.zeros(N_LABEL), np.zeros(N_LABEL), drop_prob=0.02)
    np.testing.assert_array_equal(a.labels, b.labels)
    np.testing.assert_allclose(a.marginals, b.marginals, atol=1e-9)
    assert a.joint == pytest.approx(b.joint, rel=1e-9)


def test_skip_category() -> None:
    c = skip_category()
    assert c[3, 4] == 0 and c[3, 5] == 1 and c[3, 6] == 2 and c[0, 15] == 3
    assert c[7, 8] == 0  # the two central incisors: no skip across the midline
    assert (c[np.tril_indices(N_LABEL)] == -1).all()


def _jaw_desc(which: str = "lower", seed: int = 3) -> tuple[np.ndarray, bool]:
    from toothseg.auto.fdi import occlusal_and_anterior

    j = make_jaw(which, n_faces=8000, seed=seed, missing=(35,) if which == "lower" else (14,))
    ids = np.unique(j.instances[j.instances > 0])
    fr = occlusal_and_anterior(j.mesh.vertices, j.mesh.faces, j.instances)
    d = tooth_descriptors(j.mesh.vertices, j.mesh.faces, j.instances, fr, ids)
    return d[np.argsort(d[:, 0])], which == "upper"


def test_pair_features_are_mirror_symmetric_and_see_the_gap() -> None:
    d, upper = _jaw_desc()
    pf = pair_features(d, upper)
    t = len(d)
    assert pf.shape == (t, t, len(PAIR_FEATURE_NAMES)) and np.isfinite(pf).all()
    mirror = d[::-1].copy()
    mirror[:, 0] *= -1  # the same arch seen from the other side
    pm = pair_features(mirror, upper)
    a, b = np.triu_indices(t, 1)
    np.testing.assert_allclose(pf[a, b], pm[t - 1 - b, t - 1 - a], atol=1e-9)
    gaps = pf[np.arange(t - 1), np.arange(1, t), PAIR_FEATURE_NAMES.index("gap")]
    # the missing 35 leaves the widest free space between consecutive teeth
    assert gaps.max() > 4.0 and np.sort(gaps)[-2] < 2.0


def test_train_chain_ties_the_mirror_and_round_trips(tmp_path: Path) -> None:
    from toothseg.training.fdi_train import chain_sequences, scan_record, train_chain

    recs = []
    for which, seed in (("lower", 1), ("upper", 2)):
        j = make_jaw(which, n_faces=6000, seed=seed)
        recs.append(scan_record(j.mesh.vertices, j.mesh.faces, j.labels))
    seqs = chain_sequences(recs, (1.0,))
    assert seqs["xp"].shape[0] == 2 and seqs["n"].tolist() == [14, 14]
    clf = train_chain(seqs, hidden=8, epochs=3, batch=2)
    ch = clf.chain
    assert ch is not None
    a, b = np.triu_indices(N_LABEL, 1)
    np.testing.assert_allclose(
        ch.table[a, b], ch.table[N_LABEL - 1 - b, N_LABEL - 1 - a], atol=1e-6
    )
    np.testing.assert_allclose(ch.start, ch.end[::-1], atol=1e-6)
    path = tmp_path / "m.npz"
    clf.save(path)
    back = ToothClassifier.load(path)
    assert back.chain is not None
    d, upper = _jaw_desc("upper", 4)
    for x, y in zip(chain_potentials(d, upper, clf), chain_potentials(d, upper, back), strict=True):
        np.testing.assert_allclose(x, y)
    un = chain_potentials(d, upper, clf)[0]
    np.testing.assert_allclose(
        np.logaddexp.reduce(un, axis=1), 0.0, atol=1e-9
    )  # per-tooth normalised
    # a file whose pair features do not match this code is refused
    z = dict(np.load(path))
    z["pair_feature_names"] = np.array(["gap"])
    np.savez(tmp_path / "bad.npz", **z)
    with pytest.raises(ModelError, match="pair features"):
        ToothClassifier.load(tmp_path / "bad.npz")


def test_structured_model_file_is_structured_and_fully_held_out() -> None:
    # models/toothseg_fdi_chain.npz: the structured model of benchmarks/results/fdi.md (not
    # yet the default: it misnumbers a synthetic upper jaw without 14 and 24, see MODEL_CARD.md)
    path = Path(__file__).resolve().parents[2] / "models" / "toothseg_fdi_chain.npz"
    clf = ToothClassifier.load(path)
    assert clf.chain is not None
    assert clf.dp_bonus == 0.0  # no in-sample width-DP vote
    assert clf.temperature == 3.0
    shipped = default_classifier()
    assert shipped is not None and shipped.chain is None  # the default is still the per-tooth MLP
