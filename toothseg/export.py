"""Write a :class:`~toothseg.segmentation.Segmentation` as Teeth3DS JSON or as GLB."""

from __future__ import annotations

import json
import struct
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from toothseg.segmentation import Segmentation

GLB_MAGIC = 0x46546C67  # b"glTF"
_JSON_CHUNK = 0x4E4F534A
_BIN_CHUNK = 0x004E4942
_FLOAT, _USHORT, _UINT, _UBYTE = 5126, 5123, 5125, 5121


def teeth_summary(seg: Segmentation) -> list[dict[str, Any]]:
    """Per tooth: FDI, vertex count, surface area (mm²), centroid and bounding box (mm).

    Area is that of the faces labelled with the tooth; the centroid is area-weighted.
    """
    v = np.asarray(seg.mesh.vertices, np.float64)
    f = np.asarray(seg.mesh.faces, np.int64)
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    cent = tri.mean(axis=1)
    codes = np.unique(seg.labels[seg.labels > 0])
    out = []
    for code in codes:
        vsel = seg.labels == code
        fsel = seg.face_labels == code
        a = area[fsel]
        tot = float(a.sum())
        c = (cent[fsel] * a[:, None]).sum(0) / tot if tot > 0 else v[vsel].mean(0)
        pts = v[vsel]
        out.append(
            {
                "fdi": int(code),
                "vertex_count": int(vsel.sum()),
                "face_count": int(fsel.sum()),
                "area_mm2": round(tot, 4),
                "centroid": [round(float(x), 4) for x in c],
                "bbox_min": [round(float(x), 4) for x in pts.min(0)],
                "bbox_max": [round(float(x), 4) for x in pts.max(0)],
            }
        )
    return out


def to_json_dict(seg: Segmentation, id_patient: str = "") -> dict[str, Any]:
    """The Teeth3DS-format document, with ToothSeg's extra keys.

    Keys: ``id_patient``, ``jaw``, ``labels`` and ``instances`` (per vertex),
    ``face_labels`` (per face), ``teeth``, ``repairs``, ``timings_ms``,
    ``model`` (name, sha256), ``version``, ``parameterization``, ``scale`` (the
    physical scales used, mm: :class:`toothseg.proxy.ScaleInfo`), ``vertex_order``.
    """
    return {
        "id_patient": id_patient,
        "jaw": seg.jaw,
        "labels": seg.labels.astype(int).tolist(),
        "instances": seg.instances.astype(int).tolist(),
        "face_labels": seg.face_labels.astype(int).tolist(),
        "teeth": teeth_summary(seg),
        "repairs": list(seg.repairs),
        "timings_ms": dict(seg.timings_ms),
        "model": dict(seg.model),
        "version": seg.version,
        "parameterization": dict(seg.parameterization),
        "scale": dict(seg.scale),
        "vertex_order": seg.mesh.vertex_order,
        "n_vertices": seg.mesh.n_vertices,
        "n_faces": seg.mesh.n_faces,
    }


def to_json_bytes(seg: Segmentation, id_patient: str = "") -> bytes:
    """:func:`to_json_dict` serialised compactly as UTF-8."""
    return json.dumps(to_json_dict(seg, id_patient), separators=(",", ":")).encode()


def _pad4(b: bytes, fill: bytes = b"\x00") -> bytes:
    return b + fill * ((4 - len(b) % 4) % 4)


def to_glb_bytes(seg: Segmentation) -> bytes:
    """The input mesh as binary glTF 2.0 with the labels attached.

    * ``_FEATURE_ID_0``: per-vertex FDI code as an UNSIGNED_SHORT SCALAR accessor
      (glTF forbids unsigned int for application attributes), referenced by the
      primitive's ``EXT_mesh_features`` extension.
    * ``COLOR_0``: the FDI legend colour per vertex, for viewers without the extension.
    * ``extras.fdi_legend``: ``{"11": {"color": [r, g, b], "vertex_count": n}, ...}``.
    """
    from toothseg.fdi import fdi_color

    v = np.ascontiguousarray(seg.mesh.vertices, np.float32)
    f = np.ascontiguousarray(seg.mesh.faces, np.uint32).reshape(-1)
    fid = np.ascontiguousarray(seg.labels, np.uint16)
    codes = [0, *sorted(int(c) for c in np.unique(seg.labels[seg.labels > 0]))]
    lut = np.zeros((max(codes) + 1, 4), np.uint8)
    legend: dict[str, Any] = {}
    for c in codes:
        rgb = [int(x) for x in fdi_color(c)]
        lut[c] = [*rgb, 255]
        legend[str(c)] = {
            "color": rgb,
            "name": "gum" if c == 0 else f"tooth {c}",
            "vertex_count": int((seg.labels == c).sum()),
        }
    col = np.ascontiguousarray(lut[seg.labels])

    blobs = [v.tobytes(), f.tobytes(), fid.tobytes(), col.tobytes()]
    views, offset, body = [], 0, b""
    targets = [34962, 34963, 34962, 34962]
    for blob, target in zip(blobs, targets, strict=True):
        blob = _pad4(blob)
        views.append({"buffer": 0, "byteOffset": offset, "byteLength": len(blob), "target": target})
        body += blob
        offset += len(blob)
    n = int(v.shape[0])
    accessors = [
        {
            "bufferView": 0,
            "componentType": _FLOAT,
            "count": n,
            "type": "VEC3",
            "min": v.min(0).astype(float).tolist() if n else [0, 0, 0],
            "max": v.max(0).astype(float).tolist() if n else [0, 0, 0],
        },
        {"bufferView": 1, "componentType": _UINT, "count": int(f.size), "type": "SCALAR"},
        {"bufferView": 2, "componentType": _USHORT, "count": n, "type": "SCALAR"},
        {"bufferView": 3, "componentType": _UBYTE, "normalized": True, "count": n, "type": "VEC4"},
    ]
    doc = {
        "asset": {"version": "2.0", "generator": f"toothseg {seg.version}"},
        "extensionsUsed": ["EXT_mesh_features"],
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "name": "scan"}],
        "meshes": [
            {
                "name": "scan",
                "primitives": [
                    {
                        "attributes": {"POSITION": 0, "_FEATURE_ID_0": 2, "COLOR_0": 3},
                        "indices": 1,
                        "mode": 4,
                        "extensions": {
                            "EXT_mesh_features": {
                                "featureIds": [
                                    {
                                        "featureCount": len(codes),
                                        "attribute": 0,
                                        "label": "fdi",
                                    }
                                ]
                            }
                        },
                    }
                ],
            }
        ],
        "buffers": [{"byteLength": len(body)}],
        "bufferViews": views,
        "accessors": accessors,
        "extras": {
            "jaw": seg.jaw,
            "fdi_legend": legend,
            "model": dict(seg.model),
            "version": seg.version,
        },
    }
    js = _pad4(json.dumps(doc, separators=(",", ":")).encode(), b" ")
    total = 12 + 8 + len(js) + 8 + len(body)
    return b"".join(
        [
            struct.pack("<III", GLB_MAGIC, 2, total),
            struct.pack("<II", len(js), _JSON_CHUNK),
            js,
            struct.pack("<II", len(body), _BIN_CHUNK),
            body,
        ]
    )
