"""The shipped model in models/: present, small, self-describing, and it finds teeth."""

from __future__ import annotations

import numpy as np
import pytest

import toothseg_models
from toothseg.auto.decode import check_metadata

pytestmark = pytest.mark.skipif(
    not toothseg_models.MODEL_PATH.is_file(), reason="no shipped model in models/"
)


def test_model_file_size_and_metadata() -> None:
    import onnxruntime as ort

    path = toothseg_models.MODEL_PATH
    assert path.name == "toothseg_unet.onnx"
    assert path.stat().st_size <= 15_000_000  # issue 3: at most 15 MB
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    meta = check_metadata(dict(sess.get_modelmeta().custom_metadata_map), str(path))
    assert (meta["input_height"], meta["input_width"]) == ("256", "1024")
    assert meta["outputs"] == "background,tooth,core"
    (inp,) = sess.get_inputs()
    assert inp.name == "image" and inp.shape[1:] == [1, 256, 1024]
    out = sess.run(["logits"], {"image": np.zeros((1, 1, 256, 1024), np.float32)})[0]
    assert out.shape == (1, 3, 256, 1024) and np.isfinite(out).all()
    assert toothseg_models.CARD_PATH.is_file()


def test_shipped_model_separates_teeth_of_a_synthetic_jaw() -> None:
    import onnxruntime as ort

    from toothseg.auto.decode import decode_logits
    from toothseg.auto.pipeline import prepare_scan
    from toothseg.eval.synthetic import make_jaw
    from toothseg.training.dataset_targets import TargetConfig, make_targets, pixel_fdi
    from toothseg.training.pixel_metrics import instance_scores

    sj = make_jaw("upper", n_faces=16000, missing=(24,), seed=11)
    prep = prepare_scan(sj.mesh)
    gi = prep.gimage
    sess = ort.InferenceSession(str(toothseg_models.MODEL_PATH), providers=["CPUExecutionProvider"])
    logits = sess.run(["logits"], {"image": np.asarray(gi.image, np.float32)[None, None]})[0]
    inst = decode_logits(logits, "background,tooth,core")
    fdi = pixel_fdi(
        np.asarray(gi.pix2face), np.asarray(prep.work.face_map), np.asarray(sj.face_labels)
    )
    truth = make_targets(fdi, TargetConfig.for_scale(1))["instances"]
    s = instance_scores(inst, truth)
    assert s["teeth"] == 13
    assert s["found"] >= 12 and s["merged"] == 0
