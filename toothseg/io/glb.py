"""Binary glTF (GLB): the triangles of every mesh primitive, through trimesh."""

from __future__ import annotations

import io
import json
import struct
from typing import Any

import numpy as np

from toothseg.errors import (
    InvalidMeshError,
    MeshFormatError,
)
from toothseg.io._common import (
    _AS_IN_FILE,
    _check_face_budget,
    _finalize,
    _import_trimesh,
)
from toothseg.types import Mesh


def gltf_index(value: object, items: list[Any], what: str) -> Any:
    """``items[value]`` for a glTF index: a JSON integer in range (Python's negative
    indices and booleans are not glTF indices; ``"indices": -1`` once counted the wrong
    accessor).
    """
    if type(value) is not int or not 0 <= value < len(items):
        raise ValueError(f"{what} index {value!r} is not one of the {len(items)} items")
    return items[value]


def _glb_face_count(data: bytes) -> int:
    """Triangle count declared in the GLB JSON chunk (for the size check)."""
    if len(data) < 20:
        raise MeshFormatError(f"GLB file is truncated: {len(data)} bytes")
    magic, _version, length = struct.unpack_from("<4sII", data, 0)
    if magic != b"glTF":
        raise MeshFormatError("not a GLB file: GLB files start with the magic bytes 'glTF'")
    if len(data) < length:
        raise MeshFormatError(
            f"GLB file is truncated: header declares {length} bytes, got {len(data)}"
        )
    chunk_len, chunk_type = struct.unpack_from("<II", data, 12)
    if chunk_type != 0x4E4F534A or 20 + chunk_len > len(data):
        raise MeshFormatError("GLB file has no valid JSON chunk")
    try:
        doc = json.loads(data[20 : 20 + chunk_len].decode("utf-8"))
        accessors = doc.get("accessors", [])
        total = 0
        for mesh in doc.get("meshes", []):
            for prim in mesh.get("primitives", []):
                if prim.get("mode", 4) != 4:
                    continue
                attributes = prim.get("attributes", {})
                pos = (
                    gltf_index(attributes["POSITION"], accessors, "POSITION accessor")
                    if "POSITION" in attributes
                    else None
                )
                acc = (
                    gltf_index(prim["indices"], accessors, "indices accessor")
                    if "indices" in prim
                    else pos
                )
                if acc is not None:
                    total += int(acc["count"]) // 3
    except (ValueError, KeyError, IndexError, TypeError, AttributeError):
        raise MeshFormatError("GLB JSON chunk is malformed") from None
    return total


def _load_glb(data: bytes, max_faces: int) -> Mesh:
    _import_trimesh()
    import trimesh

    declared = _glb_face_count(data)
    _check_face_budget(declared, max_faces)
    scene = trimesh.load(io.BytesIO(data), file_type="glb", process=False, maintain_order=True)
    if isinstance(scene, trimesh.Trimesh):
        meshes = [scene]
    elif isinstance(scene, trimesh.Scene):
        meshes = []
        for node in scene.graph.nodes_geometry:
            transform, name = scene.graph[node]
            geom = scene.geometry[name]
            if isinstance(geom, trimesh.Trimesh):
                g = geom.copy()
                if not np.allclose(transform, np.eye(4)):
                    g.vertices = trimesh.transform_points(geom.vertices, transform)
                meshes.append(g)
    else:
        meshes = []
    if not meshes:
        raise InvalidMeshError("GLB file contains no triangle mesh (empty scene or point cloud)")
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    vertices = np.concatenate([np.asarray(m.vertices) for m in meshes])
    faces = np.concatenate(
        [np.asarray(m.faces, np.int64) + o for m, o in zip(meshes, offsets, strict=True)]
    )
    order = (
        _AS_IN_FILE
        if len(meshes) == 1
        else _AS_IN_FILE + "; meshes concatenated in scene-node order"
    )
    return _finalize(vertices, faces, "glb", order, max_faces)
