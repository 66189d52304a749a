"""Arch trimming and the whole geometric core on synthetic and real scans."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from toothseg.auto.geometry_image import build_geometry_image
from toothseg.auto.parameterize import harmonic_rectangle
from toothseg.auto.trim import is_disk, occlusal_axis, trim_to_arch
from toothseg.eval.synthetic import make_jaw
from toothseg.geometry.curvature import mean_curvature
from toothseg.types import Mesh, WorkMesh


def _work(v: np.ndarray, f: np.ndarray) -> WorkMesh:
    return WorkMesh(v, f, np.arange(len(v)), np.arange(len(f)))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_occlusal_axis_points_to_the_cusps_in_any_pose(seed: int) -> None:
    jaw = make_jaw("lower", n_faces=8000, seed=seed)
    v, f = jaw.mesh.vertices, jaw.mesh.faces
    z0 = occlusal_axis(v, f)
    teeth = jaw.labels > 0
    # crowns stick out of the gum along the occlusal axis
    assert (v[teeth] @ z0).mean() > (v[~teeth] @ z0).mean()
    R = trimesh.transformations.random_rotation_matrix(np.random.default_rng(seed).random(3))[
        :3, :3
    ]
    z1 = occlusal_axis(v @ R.T, f)
    assert np.dot(z1, R @ z0) > 0.999
    assert np.isclose(np.linalg.norm(z1), 1.0)


def test_trim_keeps_teeth_and_a_disk_on_synthetic_jaw() -> None:
    jaw = make_jaw("upper", n_faces=12000, seed=3)
    v, f = jaw.mesh.vertices, jaw.mesh.faces
    if not is_disk(f, len(v)):
        pytest.skip("synthetic jaw is not a disk")
    out = trim_to_arch(_work(v, f))
    assert is_disk(out.faces, len(out.vertices))
    assert not (jaw.labels[out.trimmed_vertices] > 0).any()
    assert np.array_equal(out.vertices, v[out.vertex_map])
    assert any(s.action.startswith("trim") for s in out.repairs)


def test_trim_clips_ears() -> None:
    # a flat strip plus one ear triangle hanging off its boundary
    x = np.linspace(0, 40, 41)
    y = np.linspace(0, 10, 11)
    X, Y = np.meshgrid(x, y)
    v = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1)
    idx = np.arange(v.shape[0]).reshape(11, 41)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    f = np.concatenate(
        [np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)]
    )
    v = np.vstack([v, [[20.5, -0.8, 0.0]]])
    f = np.vstack([f, [[20, len(v) - 1, 21]]])
    assert is_disk(f, len(v))
    out = trim_to_arch(_work(v, f), geodesic_mm=1e9, band_mm=1e9)
    assert is_disk(out.faces, len(out.vertices))
    assert len(v) - 1 in out.trimmed_vertices
    assert harmonic_rectangle(out.vertices, out.faces).flipped == 0


def test_trim_refuses_non_disk_gracefully() -> None:
    s = trimesh.creation.icosphere(subdivisions=2)
    out = trim_to_arch(_work(s.vertices, s.faces))
    assert out.repairs[-1].action == "trim_skipped"
    assert len(out.faces) == len(s.faces)


# ---------------------------------------------------------------- real scans

SUBSET = [
    "007_U", "008_U", "009_U", "020_U", "036_U", "046_U", "071_U", "075_U",
    "007_L", "008_L", "013_L", "033_L", "036_L", "061_L", "074_L", "090_L",
    "028_U", "038_U", "065_U", "099_L",
]  # fmt: skip


def _fdi_key(fdi: int) -> int:
    q, d = divmod(int(fdi), 10)
    return -d if q in (1, 4) else d


@pytest.mark.real_data
@pytest.mark.parametrize("name", SUBSET)
def test_real_scan_row_of_teeth(iosseg_dir: Path, name: str) -> None:
    repair = pytest.importorskip("toothseg.geometry.repair")
    from toothseg.io.mesh_io import load_mesh

    mesh: Mesh = load_mesh(iosseg_dir / f"{name}.ply")
    labels = np.asarray(json.loads((iosseg_dir / f"{name}.json").read_text())["labels"])
    work = repair.repair_topology(mesh)
    out = trim_to_arch(work)
    assert is_disk(out.faces, len(out.vertices))
    # the trim never cuts into teeth (allow a handful of stray labelled vertices)
    assert (labels[out.trimmed_vertices] > 0).sum() <= 25
    p = harmonic_rectangle(out.vertices, out.faces)
    assert p.flipped == 0
    lw = np.where(out.vertex_map >= 0, labels[np.maximum(out.vertex_map, 0)], 0)
    ids, counts = np.unique(lw[lw > 0], return_counts=True)
    teeth = ids[counts >= 20]  # a few scans carry stray single-vertex labels
    cen = np.array([p.uv[lw == t].mean(0) for t in teeth])
    keys = np.array([_fdi_key(t) for t in teeth])[np.argsort(cen[:, 0])]
    steps = np.diff(keys)
    assert (steps > 0).all() or (steps < 0).all(), f"teeth out of order along u: {keys}"
    # a row, not a U: every tooth centroid well inside the rectangle's height
    # (008_U, the hardest, is a slanted row reaching v = 0.95)
    assert (cen[:, 1] > 0.1).all() and (cen[:, 1] < 0.97).all()
    g = build_geometry_image(out.vertices, out.faces, p.uv, mean_curvature(out.vertices, out.faces))
    assert g.valid.mean() > 0.9
