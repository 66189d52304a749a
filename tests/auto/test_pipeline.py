"""End-to-end pipeline with the oracle mask: order, repair, invariance, accuracy."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from toothseg.auto.pipeline import prepare_scan, segment
from toothseg.eval.metrics import area_accuracy
from toothseg.eval.synthetic import make_jaw
from toothseg.types import Mesh


@pytest.fixture(scope="module")
def jaw():
    return make_jaw("lower", n_faces=20000, seed=3, missing=(35,))


@pytest.fixture(scope="module")
def seg(jaw):
    return segment(jaw.mesh, oracle_face_labels=jaw.face_labels)


def test_oracle_pipeline_is_accurate_on_synthetic(jaw, seg):
    assert seg.labels.shape == (jaw.mesh.n_vertices,)
    assert seg.face_labels.shape == (jaw.mesh.n_faces,)
    acc = area_accuracy(jaw.mesh.vertices, jaw.mesh.faces, jaw.face_labels, seg.face_labels)
    assert acc > 0.98
    assert set(np.unique(seg.labels)) == set(np.unique(jaw.labels))
    assert seg.jaw == "lower"
    assert seg.instances.max() == len(np.unique(jaw.labels)) - 1
    assert set(seg.timings_ms) >= {"load", "repair", "parameterize", "inference", "refine", "total"}
    assert seg.parameterization["flipped_triangles"] == 0
    assert seg.parameterization["solver"]


def test_prepared_scan_image_and_maps(jaw):
    prep = prepare_scan(jaw.mesh)
    g = prep.gimage
    assert g.image.shape == (256, 1024) and g.pix2face.shape == (256, 1024)
    assert g.pix2face.max() < len(prep.work.faces)
    assert (g.pix2face >= 0).mean() > 0.95  # the rectangle is covered
    assert prep.param.flipped == 0


def test_labels_follow_input_order(jaw, seg):
    rng = np.random.default_rng(0)
    vperm = rng.permutation(jaw.mesh.n_vertices)
    fperm = rng.permutation(jaw.mesh.n_faces)
    inv = np.argsort(vperm)
    mesh = Mesh(jaw.mesh.vertices[vperm], inv[jaw.mesh.faces][fperm])
    seg2 = segment(mesh, oracle_face_labels=jaw.face_labels[fperm])
    agree = (seg2.labels == seg.labels[vperm]).mean()
    assert agree > 0.995


def test_rigid_pose_gives_same_labels(jaw, seg):
    rot = Rotation.from_euler("xyz", [130, -40, 75], degrees=True).as_matrix()
    mesh = Mesh(jaw.mesh.vertices @ rot.T + [12.0, -40.0, 7.0], jaw.mesh.faces)
    seg2 = segment(mesh, oracle_face_labels=jaw.face_labels)
    assert (seg2.labels == seg.labels).mean() > 0.995
    assert seg2.jaw == seg.jaw


def test_islands_and_degenerate_faces_get_labels(jaw):
    v, f = jaw.mesh.vertices, jaw.mesh.faces
    n = len(v)
    # a stray island next to tooth 46 and a degenerate (zero-area) face
    tooth = jaw.labels == 46
    c = v[tooth].mean(0)
    island_v = c + np.array([[0, 0, 0.4], [0.5, 0, 0.4], [0, 0.5, 0.4]])
    f2 = np.vstack([f, [[n, n + 1, n + 2]], [[0, 0, 1]]])
    v2 = np.vstack([v, island_v])
    truth = np.concatenate([jaw.face_labels, [46, 0]])
    seg = segment(Mesh(v2, f2), oracle_face_labels=truth)
    assert seg.labels.shape == (n + 3,) and seg.face_labels.shape == (len(f2),)
    assert (seg.labels[n:] == 46).all()
    assert any(r["action"] for r in seg.repairs)


def test_json_round_trip(seg):
    doc = json.loads(json.dumps(seg.to_dict()))
    assert doc["jaw"] == "lower" and len(doc["labels"]) == seg.mesh.n_vertices


@pytest.mark.real_data
def test_oracle_on_real_scans(iosseg_dir):
    from toothseg.io.mesh_io import load_mesh

    accs = []
    for name in ("007_U", "010_L", "020_U"):
        mesh = load_mesh(iosseg_dir / f"{name}.ply")
        truth = json.loads((iosseg_dir / f"{name}.json").read_text())
        seg = segment(mesh, oracle_face_labels=np.asarray(truth["face_labels"]))
        accs.append(
            area_accuracy(
                mesh.vertices, mesh.faces, np.asarray(truth["face_labels"]), seg.face_labels
            )
        )
        assert seg.jaw == truth["jaw"]
    assert min(accs) > 0.95, accs
