"""Write a :class:`~toothseg.segmentation.Segmentation` as Teeth3DS JSON or as GLB."""

from __future__ import annotations

import json
import struct
from pathlib import PurePosixPath
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike

from toothseg.geometry.topology import face_areas, face_normals, vertex_normal_sums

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
    area = face_areas(v, f)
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
                "fdi_confidence": _conf(seg, int(code)),
                "fdi_runner_up": int(getattr(seg, "fdi_runner_up", {}).get(int(code), 0)),
            }
        )
    return out


def _conf(seg: Segmentation, code: int) -> float | None:
    c = getattr(seg, "fdi_confidence", {}).get(code)
    return None if c is None or not np.isfinite(c) else round(float(c), 4)


def patient_id(name: str | None) -> str:
    r"""The ``id_patient`` written for a scan named ``name``: its base name without the extension.

    The command line (``toothseg segment SCAN``) and the service (the upload's file
    name) both use this, so the same file gives the same document either way.

    Parameters
    ----------
    name : str or None
        A path or file name (``/scans/p042_lower.ply``, ``C:\scans\p042_lower.ply``).

    Returns
    -------
    str
        ``"p042_lower"``; ``""`` when there is no name.
    """
    if not name:
        return ""
    base = PurePosixPath(str(name).replace("\\", "/")).name
    stem = PurePosixPath(base).stem
    return stem


def to_json_dict(seg: Segmentation, id_patient: str = "") -> dict[str, Any]:
    """The Teeth3DS-format document, with ToothSeg's extra keys.

    Keys: ``id_patient``, ``jaw``, ``labels`` and ``instances`` (per vertex),
    ``face_labels`` (per face), ``teeth``, ``repairs``, ``timings_ms``,
    ``model`` (name, sha256), ``version``, ``parameterization``, ``scale`` (the
    physical scales used, mm: :class:`toothseg.auto.proxy.ScaleInfo`),
    ``numbering_confidence`` (0-1, null for the width DP), ``numbering`` (method and
    client hints), ``warnings`` (contradicted hints), ``vertex_order``.  Each tooth of
    ``teeth`` carries ``fdi_confidence`` (0-1) and ``fdi_runner_up`` (FDI, 0 = none).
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
        "numbering_confidence": (
            None
            if not np.isfinite(seg.numbering_confidence)
            else round(float(seg.numbering_confidence), 4)
        ),
        "numbering": dict(seg.numbering),
        "warnings": list(seg.warnings),
        "vertex_order": seg.mesh.vertex_order,
        "n_vertices": seg.mesh.n_vertices,
        "n_faces": seg.mesh.n_faces,
    }


def to_json_bytes(seg: Segmentation, id_patient: str = "") -> bytes:
    """:func:`to_json_dict` serialised compactly as UTF-8."""
    return json.dumps(to_json_dict(seg, id_patient), separators=(",", ":")).encode()


def _pad4(b: bytes, fill: bytes = b"\x00") -> bytes:
    return b + fill * ((4 - len(b) % 4) % 4)


def srgb_to_linear(rgb: ArrayLike) -> np.ndarray:
    """Convert 8-bit sRGB colours to linear-light values in [0, 1].

    glTF defines ``COLOR_0`` (like ``baseColorFactor``) in linear space; a viewer
    multiplies it into the lighting and encodes the result back to sRGB for display, so
    an unlit, white-lit surface shows the original 8-bit colour again.

    Parameters
    ----------
    rgb : array_like of int, shape (..., 3)
        sRGB components in 0..255.

    Returns
    -------
    numpy.ndarray of float64, shape (..., 3)
        Linear components (IEC 61966-2-1 transfer function).
    """
    c = np.asarray(rgb, np.float64) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(lin: ArrayLike) -> np.ndarray:
    """Inverse of :func:`srgb_to_linear`: linear values in [0, 1] to 8-bit sRGB.

    Parameters
    ----------
    lin : array_like of float, shape (..., 3)

    Returns
    -------
    numpy.ndarray of int64, shape (..., 3)
        Rounded sRGB components in 0..255.
    """
    c = np.clip(np.asarray(lin, np.float64), 0.0, 1.0)
    s = np.where(c <= 0.0031308, c * 12.92, 1.055 * c ** (1 / 2.4) - 0.055)
    return np.rint(s * 255.0).astype(np.int64)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit area-weighted vertex normals.

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (m, 3) int

    Returns
    -------
    (n, 3) float32
        Unit length for every vertex (as glTF requires of ``NORMAL``): a vertex on no
        face of positive area (unreferenced, or only on degenerate faces) gets the mean
        normal of the mesh, or +Z when that is zero too.
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    vn = vertex_normal_sums(v, f)  # each face's normal (length 2 x area) at its corners
    fallback = face_normals(v, f, unit=False).sum(0)
    fl = np.linalg.norm(fallback)
    fallback = fallback / fl if fl > 0 else np.array([0.0, 0.0, 1.0])
    length = np.linalg.norm(vn, axis=1)
    # below this the direction is float noise (a flat fan of slivers); use the fallback
    ok = length > 1e-12 * max(1.0, float(np.abs(v).max()) ** 2 if v.size else 1.0)
    vn[ok] /= length[ok, None]
    vn[~ok] = fallback
    out = vn.astype(np.float32)
    # renormalise in float32 so the stored vectors are unit to float32 precision
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    return np.ascontiguousarray(out)


def to_glb_bytes(seg: Segmentation) -> bytes:
    """The input mesh as binary glTF 2.0 with the labels attached.

    The file passes the Khronos glTF-Validator with 0 errors and 0 warnings
    (``tests/io/test_export_validator.py`` runs it).

    * ``POSITION``, ``NORMAL`` (unit, area-weighted) and the triangle indices, in the
      input's vertex and face order.
    * ``_FEATURE_ID_0``: per-vertex FDI code as an UNSIGNED_SHORT SCALAR accessor
      (glTF forbids unsigned int for application attributes) in a buffer view with
      ``byteStride`` 4, since vertex attributes must be aligned to 4 bytes; referenced
      by the primitive's ``EXT_mesh_features`` extension.
    * ``COLOR_0``: the FDI legend colour per vertex as FLOAT VEC3 in linear space, as
      glTF defines it, so a viewer displays the legend's sRGB colour; for viewers
      without the extension.
    * One double-sided material (white, rough, not metallic), so that an open jaw
      scan is visible from below as well.
    * ``extras.fdi_legend``: ``{"11": {"color": [r, g, b], "vertex_count": n}, ...}``,
      colours in 8-bit sRGB.

    Parameters
    ----------
    seg : Segmentation

    Returns
    -------
    bytes
        The GLB file.
    """
    from toothseg.auto.fdi import fdi_color

    v = np.ascontiguousarray(seg.mesh.vertices, np.float32)
    f = np.ascontiguousarray(seg.mesh.faces, np.uint32).reshape(-1)
    n = int(v.shape[0])
    normals = vertex_normals(seg.mesh.vertices, seg.mesh.faces)
    fid = np.zeros((n, 2), np.uint16)  # value + 2 bytes of padding: byteStride 4
    fid[:, 0] = seg.labels
    codes = [0, *sorted(int(c) for c in np.unique(seg.labels[seg.labels > 0]))]
    lut = np.zeros((max(codes) + 1, 3), np.float32)
    legend: dict[str, Any] = {}
    for c in codes:
        rgb = [int(x) for x in fdi_color(c)]
        lut[c] = srgb_to_linear(rgb)
        legend[str(c)] = {
            "color": rgb,
            "name": "gum" if c == 0 else f"tooth {c}",
            "vertex_count": int((seg.labels == c).sum()),
        }
    col = np.ascontiguousarray(lut[seg.labels])

    # (data, target, byteStride or None)
    blobs = [
        (v.tobytes(), 34962, None),
        (normals.tobytes(), 34962, None),
        (f.tobytes(), 34963, None),
        (fid.tobytes(), 34962, 4),
        (col.tobytes(), 34962, None),
    ]
    views, offset, body = [], 0, b""
    for blob, target, stride in blobs:
        view: dict[str, Any] = {
            "buffer": 0,
            "byteOffset": offset,
            "byteLength": len(blob),
            "target": target,
        }
        if stride is not None:
            view["byteStride"] = stride
        views.append(view)
        blob = _pad4(blob)
        body += blob
        offset += len(blob)
    accessors = [
        {
            "bufferView": 0,
            "componentType": _FLOAT,
            "count": n,
            "type": "VEC3",
            "min": v.min(0).astype(float).tolist() if n else [0, 0, 0],
            "max": v.max(0).astype(float).tolist() if n else [0, 0, 0],
        },
        {"bufferView": 1, "componentType": _FLOAT, "count": n, "type": "VEC3"},
        {"bufferView": 2, "componentType": _UINT, "count": int(f.size), "type": "SCALAR"},
        {"bufferView": 3, "componentType": _USHORT, "count": n, "type": "SCALAR"},
        {"bufferView": 4, "componentType": _FLOAT, "count": n, "type": "VEC3"},
    ]
    doc = {
        "asset": {"version": "2.0", "generator": f"toothseg {seg.version}"},
        "extensionsUsed": ["EXT_mesh_features"],
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "name": "scan"}],
        "materials": [
            {
                "name": "scan",
                "doubleSided": True,
                "pbrMetallicRoughness": {
                    "baseColorFactor": [1.0, 1.0, 1.0, 1.0],
                    "metallicFactor": 0.0,
                    "roughnessFactor": 0.7,
                },
            }
        ],
        "meshes": [
            {
                "name": "scan",
                "primitives": [
                    {
                        "attributes": {
                            "POSITION": 0,
                            "NORMAL": 1,
                            "_FEATURE_ID_0": 3,
                            "COLOR_0": 4,
                        },
                        "indices": 2,
                        "material": 0,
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
