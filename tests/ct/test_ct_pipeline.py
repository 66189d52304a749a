"""CT volume in, one closed mesh per tooth out: phantoms with known per-tooth truth."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from toothseg.ct.evaluate import score_phantom
from toothseg.ct.phantom import ALL_FDI, make_phantom, rotation
from toothseg.ct.pipeline import CTSettings, reconstruct
from toothseg.ct.surface import mesh_checks, self_intersections
from toothseg.io.volume import load_volume, write_dicom_series, write_nifti

# the anterior sextants of both jaws: 12 teeth, small enough for a fast test
ANTERIOR_ONLY = tuple(c for c in ALL_FDI if c % 10 >= 4)


@pytest.fixture(scope="module")
def phantom():
    return make_phantom(
        spacing=(0.45, 0.4, 0.5), missing=ANTERIOR_ONLY, fillings=(13,), seed=3, supersample=1
    )


@pytest.fixture(scope="module")
def result(phantom):
    return reconstruct(phantom.volume)


def test_every_tooth_found_separate_and_numbered(phantom, result):
    sc = score_phantom(result, phantom)
    assert sc["n_true"] == 12
    assert sc["found_fraction"] == 1.0
    assert sc["merged_pairs"] == []
    assert sc["fdi_accuracy"] == 1.0
    assert sc["mean_dice"] > 0.88
    assert sc["min_dice"] > 0.8
    assert sorted(t.fdi for t in result.teeth) == sorted(phantom.teeth)


def test_touching_teeth_really_touch_in_the_truth(phantom):
    lab = phantom.labels
    a, b = lab[:-1], lab[1:]
    touching = {
        tuple(sorted(p))
        for p in zip(
            a[(a > 0) & (b > 0) & (a != b)].tolist(),
            b[(a > 0) & (b > 0) & (a != b)].tolist(),
            strict=True,
        )
    }
    assert {(11, 21), (11, 12)} & touching  # the phantom's crowns have no gap


def test_measurements_against_truth(phantom, result):
    truth = phantom.teeth
    errs = []
    for t in result.teeth:
        tr = truth[t.fdi]
        assert abs(t.crown_height_mm - tr.crown_height_mm) < 1.0, t.fdi
        # 0.4-0.5 mm voxels lose the thinnest root tips (the benchmark measures 0.3 mm)
        errs.append(abs(t.root_length_mm - tr.root_length_mm))
        assert errs[-1] < 4.0, t.fdi
        assert np.degrees(np.arccos(np.clip(np.dot(t.axis_direction, tr.axis), -1, 1))) < 10.0, (
            t.fdi
        )
        assert np.linalg.norm(t.apex - tr.apex) < 4.5, t.fdi
        assert abs(np.linalg.norm(t.axis_direction) - 1.0) < 1e-9
    assert np.median(errs) < 1.5


def test_every_mesh_closed_manifold_outward(result):
    import manifold3d

    assert result.teeth
    for t in result.teeth:
        m = trimesh.Trimesh(t.vertices, t.faces, process=True)
        assert m.is_watertight and m.is_winding_consistent and m.volume > 0, t.fdi
        assert mesh_checks(t.vertices, t.faces)["manifold"], t.fdi
        mf = manifold3d.Manifold(
            manifold3d.Mesh(
                vert_properties=np.asarray(m.vertices, np.float32),
                tri_verts=np.asarray(m.faces, np.uint32),
            )
        )
        assert mf.status() == manifold3d.Error.NoError, t.fdi
        assert mf.volume() == pytest.approx(m.volume, rel=1e-3)
        assert t.watertight and t.manifold
        assert self_intersections(t.vertices, t.faces) == 0, t.fdi
        assert len(t.normals) == len(t.vertices)


def test_glb_has_one_node_per_tooth_in_world_mm(result, phantom):
    scene = trimesh.load(io.BytesIO(result.to_glb_bytes()), file_type="glb")
    names = sorted(scene.graph.nodes_geometry)
    assert names == sorted(f"tooth_{t.fdi:02d}" for t in result.teeth)
    for t in result.teeth:
        name = f"tooth_{t.fdi:02d}"
        geom = scene.geometry[scene.graph[name][1]]
        tf = scene.graph[name][0]
        np.testing.assert_allclose(tf, np.eye(4))
        assert geom.is_watertight and geom.volume > 0
        centre = geom.vertices.mean(0)
        truth_c = phantom.volume.world(np.argwhere(phantom.labels == t.fdi)).mean(0)
        assert np.linalg.norm(centre - truth_c) < 3.0


def test_empty_result_is_a_valid_glb(result):
    import dataclasses

    empty = dataclasses.replace(result, teeth=[])
    blob = empty.to_glb_bytes()
    assert blob[:4] == b"glTF" and int.from_bytes(blob[8:12], "little") == len(blob)
    assert len(trimesh.load(io.BytesIO(blob), file_type="glb").geometry) == 0


def test_json_document(result):
    doc = json.loads(result.to_json_bytes())
    assert doc["frame"] == "RAS"
    assert doc["threshold_hu"] == pytest.approx(result.threshold_hu, abs=0.01)
    assert len(doc["spacing"]) == 3 and doc["spacing"][2] == pytest.approx(0.5)
    assert "total" in doc["timings_ms"]
    keys = {
        "fdi",
        "volume_mm3",
        "root_length_mm",
        "crown_height_mm",
        "apex",
        "axis_origin",
        "axis_direction",
        "watertight",
    }
    assert doc["teeth"] and all(keys <= set(t) for t in doc["teeth"])
    assert all(t["watertight"] is True and t["volume_mm3"] > 100 for t in doc["teeth"])


def test_threshold_override_and_jaw_filter(phantom):
    upper = reconstruct(phantom.volume, jaw="upper", settings=CTSettings(threshold_hu=1400.0))
    assert upper.threshold_hu == 1400.0
    assert sorted(t.fdi for t in upper.teeth) == [11, 12, 13, 21, 22, 23]


def test_nifti_and_dicom_of_one_phantom_give_the_same_teeth(tmp_path: Path):
    keep = {11, 21, 31, 41}
    ph = make_phantom(
        spacing=(0.4, 0.45, 0.5),
        missing=tuple(c for c in ALL_FDI if c not in keep),
        seed=11,
        supersample=1,
        grid_rotation=rotation(0.0, 0.0, 15.0),
    )
    write_nifti(ph.volume, tmp_path / "p.nii.gz")
    write_dicom_series(ph.volume, tmp_path / "dcm")
    a = reconstruct(tmp_path / "p.nii.gz")
    b = reconstruct(tmp_path / "dcm")
    assert load_volume(tmp_path / "dcm").source == "dicom"
    assert sorted(t.fdi for t in a.teeth) == sorted(t.fdi for t in b.teeth) == sorted(keep)
    va = {t.fdi: t.volume_mm3 for t in a.teeth}
    for t in b.teeth:
        assert t.volume_mm3 == pytest.approx(va[t.fdi], rel=0.01)
    ca = {t.fdi: t.apex for t in a.teeth}
    for t in b.teeth:
        np.testing.assert_allclose(t.apex, ca[t.fdi], atol=0.05)


def test_pose_oblique_grid_and_missing_tooth():
    """Head turned and tilted, an oblique anisotropic voxel grid, tooth 12 and 32 missing."""
    ph = make_phantom(
        spacing=(0.4, 0.5, 0.45),
        missing=ANTERIOR_ONLY + (12, 32, 23, 43),
        pose=(8.0, -6.0, 4.0),
        grid_rotation=rotation(20.0, 10.0, 0.0),
        seed=5,
        noise_hu=80.0,
        supersample=1,
    )
    res = reconstruct(ph.volume)
    sc = score_phantom(res, ph)
    assert sc["n_true"] == 8
    assert sc["found_fraction"] == 1.0 and sc["merged_pairs"] == []
    assert sc["fdi_accuracy"] == 1.0, sc["per_tooth"]
    assert sc["mean_dice"] > 0.85
