"""Mask post-processing and the ONNX model wrapper."""

from __future__ import annotations

import numpy as np
import pytest

from toothseg.auto.inference import (
    OnnxSegmenter,
    mask_to_instances,
    oracle_instances,
    remove_small_islands,
    shrink_instances,
)
from toothseg.errors import ModelError

onnx = pytest.importorskip("onnx")


def _tiny_model(path, h=32, w=128, name_in="image", name_out="logits", meta=True):
    """A 1x1-conv 'U-Net': tooth logit = input, background logit = -input."""
    from onnx import TensorProto, helper, numpy_helper

    weight = numpy_helper.from_array(np.array([-1.0, 1.0], np.float32).reshape(2, 1, 1, 1), "W")
    node = helper.make_node("Conv", [name_in, "W"], [name_out])
    graph = helper.make_graph(
        [node],
        "tiny",
        [helper.make_tensor_value_info(name_in, TensorProto.FLOAT, ["N", 1, h, w])],
        [helper.make_tensor_value_info(name_out, TensorProto.FLOAT, ["N", 2, h, w])],
        initializer=[weight],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    if meta:
        for k, v in {
            "producer": "toothseg",
            "model_format": "toothseg-unet-v1",
            "input_height": h,
            "input_width": w,
            "outputs": "background,tooth",
        }.items():
            entry = model.metadata_props.add()
            entry.key, entry.value = k, str(v)
    onnx.save(model, str(path))
    return path


def test_remove_small_islands_uses_tenth_of_top16_mean():
    img = np.zeros((60, 200), np.int32)
    img[5:25, 5:25] = 1  # 400 px
    img[5:25, 40:60] = 2  # 400 px
    img[40:45, 100:107] = 3  # 35 px < 0.1 * mean(400, 400, 35) = 27.8? no: keep
    img[50:52, 150:152] = 4  # 4 px: noise
    out = remove_small_islands(img)
    assert out.max() == 3
    assert (out[50:52, 150:152] == 0).all()
    assert (out[40:45, 100:107] > 0).all()
    # a stray blob carrying the id of a real tooth is removed too
    img2 = img.copy()
    img2[58, 190] = 1
    assert remove_small_islands(img2)[58, 190] == 0


def test_shrink_separates_touching_teeth():
    img = np.zeros((20, 40), np.int32)
    img[2:18, 2:20] = 1
    img[2:18, 20:38] = 2  # touching tooth 1 along column 20
    out = shrink_instances(img, 2)
    cols1 = np.flatnonzero((out == 1).any(0))
    cols2 = np.flatnonzero((out == 2).any(0))
    assert cols2.min() - cols1.max() - 1 == 4  # a 2*px gap
    assert (out[:4] == 0).all() and (out[-4:] == 0).all()
    assert np.array_equal(shrink_instances(img, 0), img)


def test_oracle_instances_renders_face_ids():
    pix2face = np.full((8, 16), -1, np.int64)
    pix2face[:, :8] = 0
    pix2face[:, 8:] = 1
    out = oracle_instances(np.array([0, 5]), pix2face, shrink_px=0)
    assert (out[:, 8:] == 1).all() and (out[:, :8] == 0).all()


def test_mask_to_instances_components():
    prob = np.zeros((10, 30))
    prob[2:8, 2:10] = 0.9
    prob[2:8, 15:25] = 0.7
    inst = mask_to_instances(prob)
    assert set(np.unique(inst)) == {0, 1, 2}


def test_onnx_segmenter_runs_and_resizes(tmp_path):
    path = _tiny_model(tmp_path / "tiny.onnx")
    seg = OnnxSegmenter(path, threads=1)
    assert seg.input_shape == (32, 128)
    img = -np.ones((64, 256), np.float32)
    img[10:50, 20:100] = 1.0
    img[10:50, 140:220] = 1.0
    inst = seg.predict(img)
    assert inst.shape == (64, 256)
    assert set(np.unique(inst)) == {0, 1, 2}
    assert inst[30, 60] != inst[30, 180]


def test_flip_tta_flips_back(tmp_path):
    # the tiny model is a per-pixel map, so averaging with the flipped image's logits,
    # flipped back, must give exactly the plain logits; forgetting to flip back would not
    path = _tiny_model(tmp_path / "tiny.onnx")
    img = np.random.default_rng(0).normal(size=(32, 128)).astype(np.float32)
    plain = OnnxSegmenter(path, threads=1).logits(img)
    tta = OnnxSegmenter(path, threads=1, flip_tta=True).logits(img)
    assert tta.shape == plain.shape == (2, 32, 128)
    np.testing.assert_allclose(tta, plain, atol=1e-6)


def test_corrupt_or_foreign_model_fails_at_load(tmp_path):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"this is not a protobuf" * 10)
    with pytest.raises(ModelError, match="cannot load"):
        OnnxSegmenter(bad)
    foreign = _tiny_model(tmp_path / "foreign.onnx", name_in="input", name_out="output")
    with pytest.raises(ModelError, match="not a ToothSeg model"):
        OnnxSegmenter(foreign)
    no_meta = _tiny_model(tmp_path / "nometa.onnx", meta=False)
    with pytest.raises(ModelError, match="metadata"):
        OnnxSegmenter(no_meta)
    with pytest.raises(ModelError, match="not found"):
        OnnxSegmenter(tmp_path / "missing.onnx")


def test_checksum_mismatch(tmp_path):
    path = _tiny_model(tmp_path / "tiny.onnx")
    with pytest.raises(ModelError, match="sha256"):
        OnnxSegmenter(path, expected_sha256="0" * 64)
    ok = OnnxSegmenter(path)
    assert OnnxSegmenter(path, expected_sha256=ok.sha256).sha256 == ok.sha256


def test_islands_measured_by_surface_area():
    from toothseg.auto.inference import pixel_areas

    # two faces: face 0 is tiny on the surface but covers many pixels, face 1 the reverse
    v = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [10, 0, 0], [20, 0, 0], [10, 10, 0]], float)
    f = np.array([[0, 1, 2], [3, 4, 5]])
    pix2face = np.full((10, 40), -1, np.int64)
    pix2face[:, :30] = 0  # 300 px for 0.005 mm²
    pix2face[:, 32:36] = 1  # 40 px for 50 mm²
    area = pixel_areas(pix2face, v, f)
    assert area[pix2face == 0].sum() == pytest.approx(0.005)
    assert area[pix2face == 1].sum() == pytest.approx(50.0)
    inst = np.where(pix2face == 0, 1, np.where(pix2face == 1, 2, 0)).astype(np.int32)
    by_pixels = remove_small_islands(inst)
    by_area = remove_small_islands(inst, weights=area)
    assert (by_pixels[pix2face == 1] > 0).all() and (by_pixels[pix2face == 0] > 0).all()
    assert (by_area[pix2face == 0] == 0).all() and (by_area[pix2face == 1] > 0).all()
    with pytest.raises(ValueError, match="weights"):
        remove_small_islands(inst, weights=area[:5])


def test_unsure_instances_are_dropped_and_sure_ones_kept():
    from toothseg.auto.decode import decode_probs, drop_unsure

    prob = np.zeros((40, 120), np.float32)
    prob[5:35, 5:35] = 0.97  # a tooth
    prob[5:35, 45:75] = 0.9
    prob[10:20, 100:118] = 0.65  # a blob that just crosses the 0.5 threshold
    inst = decode_probs(prob, min_fraction=0)
    assert inst.max() == 3
    kept = decode_probs(prob, min_fraction=0, min_mean_prob=0.8)
    assert kept.max() == 2
    assert (
        (kept[10:20, 100:118] == 0).all()
        and (kept[5:35, 5:35] > 0).all()
        and (kept[5:35, 45:75] > 0).all()
    )
    # a tooth with an unsure fringe is kept whole: the mean, not the minimum, decides
    prob[5:35, 35:45] = 0.55
    fringe = drop_unsure(decode_probs(prob, min_fraction=0), prob, 0.8)
    assert fringe.max() == 1 and (fringe[5:35, 5:75] > 0).all()
    assert np.array_equal(drop_unsure(inst, prob, 0.0) > 0, inst > 0)
    with pytest.raises(ValueError, match="shape"):
        drop_unsure(inst, prob[:, :10], 0.8)
