"""Tests of FDI numbering and jaw detection (toothseg.auto.fdi)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from toothseg.auto.fdi import (
    PALATE_THRESHOLD,
    assign_fdi,
    assign_fdi_details,
    fdi_color,
    occlusal_and_anterior,
    palate_coverage,
    valid_fdi_codes,
)
from toothseg.errors import InvalidMeshError
from toothseg.eval.synthetic import SyntheticJaw, make_jaw


def _truth(jaw: SyntheticJaw) -> dict[int, int]:
    out = {}
    for i in np.unique(jaw.instances[jaw.instances > 0]):
        out[int(i)] = int(np.bincount(jaw.labels[jaw.instances == i]).argmax())
    return out


def _run(jaw: SyntheticJaw, which: str = "auto") -> tuple[str, dict[int, int]]:
    return assign_fdi(jaw.mesh.vertices, jaw.mesh.faces, jaw.instances, jaw=which)


@pytest.mark.parametrize("which", ["lower", "upper"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_synthetic_full_arch_any_pose(which: str, seed: int) -> None:
    j = make_jaw(which, n_faces=12000, seed=seed, crowding=0.5, rotate=True)
    got_jaw, fdi = _run(j)
    assert got_jaw == which
    assert fdi == _truth(j)


@pytest.mark.parametrize(
    ("which", "missing", "third"),
    [
        ("lower", (36,), False),
        ("lower", (31, 45), True),
        ("upper", (14, 24), False),
        ("upper", (22,), True),
        ("upper", (), True),
        ("lower", (47, 37), False),
    ],
)
def test_synthetic_missing_and_third_molars(
    which: str, missing: tuple[int, ...], third: bool
) -> None:
    j = make_jaw(
        which, n_faces=12000, seed=5, crowding=0.3, rotate=True, missing=missing, third_molars=third
    )
    got_jaw, fdi = _run(j)
    assert got_jaw == which
    assert fdi == _truth(j)
    assert not set(fdi.values()) & set(missing)


def test_given_jaw_is_used() -> None:
    j = make_jaw("lower", n_faces=12000, seed=3, rotate=True)
    got_jaw, fdi = _run(j, "upper")
    assert got_jaw == "upper"
    assert set(fdi.values()) <= valid_fdi_codes("upper")
    got_jaw, fdi = _run(j, "lower")
    assert got_jaw == "lower" and fdi == _truth(j)


def test_instance_ids_need_not_be_contiguous() -> None:
    j = make_jaw("upper", n_faces=12000, seed=4, rotate=True)
    remap = np.where(j.instances > 0, j.instances * 7 + 3, 0)
    got_jaw, fdi = assign_fdi(j.mesh.vertices, j.mesh.faces, remap)
    truth = {7 * k + 3: v for k, v in _truth(j).items()}
    assert got_jaw == "upper" and fdi == truth


def test_no_teeth() -> None:
    j = make_jaw("lower", n_faces=5000, seed=0)
    assert assign_fdi(j.mesh.vertices, j.mesh.faces, np.zeros(j.mesh.n_vertices, np.int64)) == (
        "lower",
        {},
    )
    assert assign_fdi(
        j.mesh.vertices, j.mesh.faces, np.zeros(j.mesh.n_vertices, np.int64), "upper"
    ) == ("upper", {})


def test_frame_of_synthetic_jaw() -> None:
    for which in ("lower", "upper"):
        j = make_jaw(which, n_faces=12000, seed=6, rotate=True)
        fr = occlusal_and_anterior(j.mesh.vertices, j.mesh.faces, j.instances)
        assert j.occlusal is not None and j.anterior is not None
        assert fr.occlusal @ j.occlusal > np.cos(np.deg2rad(5))
        assert fr.anterior @ j.anterior > np.cos(np.deg2rad(8))
        assert abs(fr.anterior @ fr.occlusal) < 1e-9


def test_bad_input() -> None:
    j = make_jaw("lower", n_faces=5000, seed=0)
    v, f, inst = j.mesh.vertices, j.mesh.faces, j.instances
    with pytest.raises(InvalidMeshError):
        assign_fdi(v, f, inst, jaw="middle")
    with pytest.raises(InvalidMeshError):
        assign_fdi(v[:, :2], f, inst)
    with pytest.raises(InvalidMeshError):
        assign_fdi(v, f, inst[:-1])
    with pytest.raises(InvalidMeshError):
        assign_fdi(v, f + len(v), inst)
    bad = v.copy()
    bad[0, 0] = np.nan
    with pytest.raises(InvalidMeshError):
        assign_fdi(bad, f, inst)
    with pytest.raises(InvalidMeshError):
        assign_fdi(v, f, inst - 1)


def test_fdi_colors() -> None:
    codes = [0] + sorted(valid_fdi_codes("upper") | valid_fdi_codes("lower"))
    cols = [fdi_color(c) for c in codes]
    assert len(set(cols)) == len(codes)
    for c in cols:
        assert len(c) == 3 and all(isinstance(x, int) and 0 <= x <= 255 for x in c)
    r, g, b = fdi_color(0)
    assert r > 200 and r > g > 100 and b > 100  # pink
    assert fdi_color(99) == (128, 128, 128)
    assert fdi_color(11) == fdi_color(11)


# ----------------------------------------------------------------------------- real scans


def _load(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, str]:
    m = trimesh.load(path, process=False, force="mesh")
    assert isinstance(m, trimesh.Trimesh)
    d = json.loads(path.with_suffix(".json").read_text())
    return (
        np.asarray(m.vertices, np.float64),
        np.asarray(m.faces, np.int64),
        np.asarray(d["instances"]),
        np.asarray(d["labels"]),
        d["jaw"],
    )


@pytest.mark.real_data
@pytest.mark.slow
def test_real_scans_accuracy(iosseg_dir: Path) -> None:
    """Ground-truth instances of all 120 scans -> FDI; measured 97.3 % teeth, 108/120 scans,
    120/120 jaws.
    """
    n_ok = n_teeth = n_jaw = n_scans = 0
    for ply in sorted(iosseg_dir.glob("*.ply")):
        v, f, inst, lab, jaw = _load(ply)
        got_jaw, fdi = assign_fdi(v, f, inst)
        n_scans += 1
        n_jaw += got_jaw == jaw
        for i, code in fdi.items():
            n_teeth += 1
            n_ok += code == int(np.bincount(lab[inst == i]).argmax())
    assert n_scans == 120
    assert n_jaw >= 119
    assert n_ok / n_teeth >= 0.95


@pytest.mark.real_data
@pytest.mark.parametrize("name", ["007_L", "007_U", "033_U", "051_L"])
def test_real_scans_rotation_invariant(iosseg_dir: Path, name: str) -> None:
    v, f, inst, lab, jaw = _load(iosseg_dir / f"{name}.ply")
    ref = assign_fdi(v, f, inst)
    assert ref[0] == jaw
    truth = {int(i): int(np.bincount(lab[inst == i]).argmax()) for i in np.unique(inst[inst > 0])}
    assert sum(ref[1][i] == truth[i] for i in truth) >= len(truth) - 1
    for k in range(3):
        rot = Rotation.random(random_state=100 + k).as_matrix()
        moved = v @ rot.T + np.array([30.0, -12.0, 5.0]) * (k + 1)
        assert assign_fdi(moved, f, inst) == ref


def test_palate_cue_synthetic_lower_has_open_tongue_space() -> None:
    """make_jaw has no palate: the inside of the arch is empty in any pose."""
    for which in ("lower", "upper"):
        j = make_jaw(which, n_faces=12000, seed=2, rotate=True)
        cov = palate_coverage(j.mesh.vertices, j.mesh.faces, j.instances)
        assert 0.0 <= cov < PALATE_THRESHOLD
    j = make_jaw("lower", n_faces=5000, seed=0)
    assert np.isnan(
        palate_coverage(j.mesh.vertices, j.mesh.faces, np.zeros(j.mesh.n_vertices, np.int64))
    )


def test_fragment_instance_is_dropped_not_shifting() -> None:
    """A tiny extra instance (a fragment on the gum) must not renumber the real teeth."""
    j = make_jaw("lower", n_faces=12000, seed=1, rotate=True)
    truth = _truth(j)
    inst = j.instances.copy()
    gum = np.where(inst == 0)[0]
    # a small gum patch (10 vertices nearest a gum vertex beside a central incisor)
    t31 = [k for k, v in truth.items() if v == 31][0]
    c = j.mesh.vertices[inst == t31].mean(axis=0)
    g = gum[np.argsort(np.linalg.norm(j.mesh.vertices[gum] - c, axis=1))[:10]]
    inst[g] = inst.max() + 1
    got_jaw, fdi = assign_fdi(j.mesh.vertices, j.mesh.faces, inst)
    assert got_jaw == "lower"
    assert {k: fdi.get(k) for k in truth} == truth


@pytest.mark.real_data
@pytest.mark.parametrize("name", ["009_L", "009_U", "071_L", "071_U", "078_L", "019_U"])
def test_palate_cue_real_scans(iosseg_dir: Path, name: str) -> None:
    """Upper scans cover the inside of the arch (palate), lower ones leave it open; any pose."""
    v, f, inst, _, jaw = _load(iosseg_dir / f"{name}.ply")
    cov = palate_coverage(v, f, inst)
    assert (cov > PALATE_THRESHOLD) == (jaw == "upper")
    rot = Rotation.random(random_state=7).as_matrix()
    assert palate_coverage(v @ rot.T + 11.0, f, inst) == pytest.approx(cov, abs=0.03)
    d = assign_fdi_details(v, f, inst)
    assert d.jaw == jaw and d.costs["palate"] == pytest.approx(cov)


@pytest.mark.real_data
@pytest.mark.parametrize("name", ["009_L", "069_L", "072_L"])
def test_real_scans_numbered_in_order(iosseg_dir: Path, name: str) -> None:
    """Mixed dentition (molar-shaped tooth 5) is numbered in order like the annotators do."""
    v, f, inst, lab, jaw = _load(iosseg_dir / f"{name}.ply")
    got_jaw, fdi = assign_fdi(v, f, inst)
    truth = {int(i): int(np.bincount(lab[inst == i]).argmax()) for i in np.unique(inst[inst > 0])}
    assert got_jaw == jaw and fdi == truth
