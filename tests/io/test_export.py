"""JSON and GLB writers."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from toothseg.export import GLB_MAGIC, teeth_summary, to_glb_bytes, to_json_dict
from toothseg.segmentation import Segmentation
from toothseg.types import Mesh


@pytest.fixture
def seg() -> Segmentation:
    # two unit squares side by side: left = tooth 31, right = gum
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0, 0], [2, 1, 0]], float)
    f = np.array([[0, 1, 2], [0, 2, 3], [1, 4, 5], [1, 5, 2]])
    labels = np.array([31, 31, 31, 31, 0, 0], np.int32)
    return Segmentation(
        mesh=Mesh(v, f, "ply"),
        jaw="lower",
        labels=labels,
        instances=(labels > 0).astype(np.int32),
        face_labels=np.array([31, 31, 0, 0], np.int32),
        repairs=[{"action": "fill_holes", "count": 1, "detail": ""}],
        timings_ms={"load": 1.0},
        model={"name": "oracle", "sha256": ""},
        version="0.1.0",
    )


def test_json_document_is_teeth3ds_compatible(seg):
    doc = json.loads(json.dumps(to_json_dict(seg, "x")))
    for key in (
        "jaw",
        "labels",
        "instances",
        "face_labels",
        "teeth",
        "repairs",
        "timings_ms",
        "model",
        "version",
    ):
        assert key in doc
    assert doc["labels"] == [31, 31, 31, 31, 0, 0]
    assert doc["face_labels"] == [31, 31, 0, 0]
    (tooth,) = doc["teeth"]
    assert tooth["fdi"] == 31 and tooth["vertex_count"] == 4
    assert tooth["area_mm2"] == pytest.approx(1.0)
    assert tooth["centroid"] == pytest.approx([0.5, 0.5, 0.0])
    assert tooth["bbox_min"] == [0, 0, 0] and tooth["bbox_max"] == [1, 1, 0]


def _parse_glb(data: bytes):
    magic, version, total = struct.unpack_from("<III", data, 0)
    assert magic == GLB_MAGIC and version == 2 and total == len(data)
    jlen, jtype = struct.unpack_from("<II", data, 12)
    doc = json.loads(data[20 : 20 + jlen])
    blen, btype = struct.unpack_from("<II", data, 20 + jlen)
    assert btype == 0x004E4942
    body = data[28 + jlen : 28 + jlen + blen]
    return doc, body


def _accessor(doc, body, idx, dtype, width):
    """Read an accessor, honouring its buffer view's byteStride."""
    acc = doc["accessors"][idx]
    view = doc["bufferViews"][acc["bufferView"]]
    item = width * np.dtype(dtype).itemsize
    stride = view.get("byteStride", item)
    start = view["byteOffset"] + acc.get("byteOffset", 0)
    rows = [np.frombuffer(body, dtype, width, start + i * stride) for i in range(acc["count"])]
    return np.array(rows, dtype).reshape(acc["count"], width)


def test_glb_carries_feature_ids_colors_and_legend(seg):
    doc, body = _parse_glb(to_glb_bytes(seg))
    prim = doc["meshes"][0]["primitives"][0]
    attrs = prim["attributes"]
    fid_acc = doc["accessors"][attrs["_FEATURE_ID_0"]]
    assert fid_acc["type"] == "SCALAR" and fid_acc["componentType"] != 5125  # not unsigned int
    fids = _accessor(doc, body, attrs["_FEATURE_ID_0"], np.uint16, 1).ravel()
    assert fids.tolist() == seg.labels.tolist()
    pos = _accessor(doc, body, attrs["POSITION"], np.float32, 3)
    assert np.allclose(pos, seg.mesh.vertices)
    idx = _accessor(doc, body, prim["indices"], np.uint32, 1).reshape(-1, 3)
    assert np.array_equal(idx, seg.mesh.faces)
    colors = _accessor(doc, body, attrs["COLOR_0"], np.float32, 3)
    assert not np.array_equal(colors[0], colors[5])  # tooth and gum differ
    assert prim["extensions"]["EXT_mesh_features"]["featureIds"][0]["attribute"] == 0
    assert "EXT_mesh_features" in doc["extensionsUsed"]
    legend = doc["extras"]["fdi_legend"]
    assert set(legend) == {"0", "31"} and legend["31"]["vertex_count"] == 4


def test_glb_loads_in_trimesh(seg):
    trimesh = pytest.importorskip("trimesh")
    import io

    scene = trimesh.load(io.BytesIO(to_glb_bytes(seg)), file_type="glb", process=False)
    (geom,) = scene.geometry.values()
    assert len(geom.vertices) == 6 and len(geom.faces) == 4


def test_teeth_summary_empty_when_no_teeth(seg):
    seg.labels[:] = 0
    seg.face_labels[:] = 0
    assert teeth_summary(seg) == []
