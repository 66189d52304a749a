"""The GLB passes the Khronos glTF-Validator, and shows what the legend says.

The validator is the npm package ``gltf-validator`` pinned in tools/gltf-validator
(package.json + package-lock.json), installed by ``npm ci`` in ``.ci/run`` and run under
the machine's Node.js by tools/gltf-validator/validate.mjs.  In CI (``CI=true``) a
missing validator fails these tests; elsewhere they skip with the command to install it.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest
from gltf_validator import problems as _problems
from gltf_validator import validate

from toothseg.auto.fdi import fdi_color
from toothseg.export import linear_to_srgb, srgb_to_linear, to_glb_bytes, vertex_normals
from toothseg.io.mesh_io import load_mesh
from toothseg.segmentation import Segmentation
from toothseg.types import Mesh

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "lower_jaw.ply"


def _seg(mesh: Mesh, labels: np.ndarray, face_labels: np.ndarray) -> Segmentation:
    return Segmentation(
        mesh=mesh,
        jaw="lower",
        labels=labels.astype(np.int32),
        instances=(labels > 0).astype(np.int32),
        face_labels=face_labels.astype(np.int32),
        repairs=[],
        timings_ms={},
        model={"name": "oracle", "sha256": ""},
        version="0.1.0",
    )


@pytest.fixture
def small() -> Segmentation:
    # an unreferenced vertex (6), a degenerate face (0, 0, 1), an odd vertex count
    v = np.array(
        [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0, 0], [2, 1, 0], [5, 5, 5]], float
    )
    f = np.array([[0, 1, 2], [0, 2, 3], [1, 4, 5], [1, 5, 2], [0, 0, 1]])
    labels = np.array([31, 31, 31, 31, 0, 0, 0])
    return _seg(Mesh(v, f, "ply"), labels, np.array([31, 31, 0, 0, 31]))


@pytest.fixture(scope="module")
def example() -> Segmentation:
    mesh = load_mesh(EXAMPLE)
    truth = json.loads(EXAMPLE.with_suffix(".json").read_text())
    return _seg(mesh, np.array(truth["labels"]), np.array(truth["face_labels"]))


def _errors_and_warnings(report: dict) -> tuple[int, int]:
    return report["issues"]["numErrors"], report["issues"]["numWarnings"]


def test_small_glb_has_no_errors_or_warnings(tmp_path, small):
    report = validate(tmp_path, to_glb_bytes(small))
    assert _errors_and_warnings(report) == (0, 0), _problems(report)
    assert report["info"]["totalVertexCount"] == 7 and report["info"]["totalTriangleCount"] == 5


def test_example_scan_glb_has_no_errors_or_warnings(tmp_path, example):
    report = validate(tmp_path, to_glb_bytes(example))
    assert _errors_and_warnings(report) == (0, 0), _problems(report)
    assert report["info"]["totalTriangleCount"] == example.mesh.n_faces
    assert report["info"]["materialCount"] == 1


def _glb_json(data: bytes) -> tuple[dict, bytes]:
    (jlen,) = struct.unpack_from("<I", data, 12)
    return json.loads(data[20 : 20 + jlen]), data[20 + jlen :]


def _rebuild(doc: dict, rest: bytes) -> bytes:
    js = json.dumps(doc).encode()
    js += b" " * ((4 - len(js) % 4) % 4)
    return (
        struct.pack("<III", 0x46546C67, 2, 20 + len(js) + len(rest))
        + struct.pack("<II", len(js), 0x4E4F534A)
        + js
        + rest
    )


def test_validator_catches_the_old_tightly_packed_feature_ids(tmp_path, small):
    """Control: the old layout (2-byte _FEATURE_ID_0, no byteStride) is an error."""
    doc, rest = _glb_json(to_glb_bytes(small))
    fid_view = doc["accessors"][doc["meshes"][0]["primitives"][0]["attributes"]["_FEATURE_ID_0"]][
        "bufferView"
    ]
    del doc["bufferViews"][fid_view]["byteStride"]
    report = validate(tmp_path, _rebuild(doc, rest))
    codes = {m["code"] for m in report["issues"]["messages"] if m["severity"] == 0}
    assert "MESH_PRIMITIVE_ACCESSOR_UNALIGNED" in codes


def _read(doc: dict, body: bytes, idx: int, dtype, width: int) -> np.ndarray:
    acc = doc["accessors"][idx]
    view = doc["bufferViews"][acc["bufferView"]]
    item = width * np.dtype(dtype).itemsize
    stride = view.get("byteStride", item)
    start = view["byteOffset"] + acc.get("byteOffset", 0)
    buf = np.frombuffer(body, np.uint8, acc["count"] * stride, start).reshape(acc["count"], stride)
    return np.ascontiguousarray(buf[:, :item]).view(dtype).reshape(acc["count"], width)


def _parts(data: bytes) -> tuple[dict, bytes]:
    doc, rest = _glb_json(data)
    (blen,) = struct.unpack_from("<I", rest, 0)
    return doc, rest[8 : 8 + blen]


def test_feature_ids_are_4_byte_aligned_and_exact(example):
    doc, body = _parts(to_glb_bytes(example))
    attrs = doc["meshes"][0]["primitives"][0]["attributes"]
    acc = doc["accessors"][attrs["_FEATURE_ID_0"]]
    view = doc["bufferViews"][acc["bufferView"]]
    assert acc["componentType"] == 5123 and view["byteStride"] == 4 and view["byteOffset"] % 4 == 0
    fid = _read(doc, body, attrs["_FEATURE_ID_0"], np.uint16, 1).ravel()
    np.testing.assert_array_equal(fid, example.labels)


def test_colors_are_linear_and_display_as_the_legend(example):
    doc, body = _parts(to_glb_bytes(example))
    attrs = doc["meshes"][0]["primitives"][0]["attributes"]
    col = _read(doc, body, attrs["COLOR_0"], np.float32, 3)
    legend = doc["extras"]["fdi_legend"]
    want = np.array([legend[str(int(c))]["color"] for c in example.labels])
    assert want.tolist() == [list(fdi_color(int(c))) for c in example.labels]
    # a viewer encodes linear -> sRGB for display: that gives the legend colour exactly
    np.testing.assert_array_equal(linear_to_srgb(col), want)
    # and the stored values really are linear, not the sRGB values divided by 255
    assert np.abs(col - want / 255.0).max() > 0.1
    np.testing.assert_allclose(col, srgb_to_linear(want), atol=1e-6)


def test_srgb_transfer_function_reference_points():
    # IEC 61966-2-1: sRGB 0.5 is linear 0.2140; 188/255 ~ linear 0.5029
    np.testing.assert_allclose(srgb_to_linear([127.5, 0, 255]), [0.21404, 0.0, 1.0], atol=1e-5)
    assert linear_to_srgb([0.5])[0] == 188


def test_normals_are_unit_and_point_like_the_faces(small, example):
    doc, body = _parts(to_glb_bytes(example))
    attrs = doc["meshes"][0]["primitives"][0]["attributes"]
    n = _read(doc, body, attrs["NORMAL"], np.float32, 3)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-6)
    v, f = example.mesh.vertices, example.mesh.faces
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True).clip(1e-30)
    # every face agrees with the normals of its corners on a smooth scan, nearly always
    agree = np.einsum("ij,ij->i", n[f[:, 0]], fn) > 0
    assert agree.mean() > 0.99
    # the small mesh: flat in z = 0, so +Z; the unreferenced vertex gets the mean normal
    ns = vertex_normals(small.mesh.vertices, small.mesh.faces)
    np.testing.assert_allclose(ns, np.tile([0, 0, 1], (7, 1)), atol=1e-7)


def test_material_is_double_sided(small):
    doc, _ = _parts(to_glb_bytes(small))
    prim = doc["meshes"][0]["primitives"][0]
    mat = doc["materials"][prim["material"]]
    assert mat["doubleSided"] is True
    assert mat["pbrMetallicRoughness"]["baseColorFactor"] == [1.0, 1.0, 1.0, 1.0]
