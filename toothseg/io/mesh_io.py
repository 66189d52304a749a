"""Loading triangle meshes (STL, PLY, OBJ, OFF, GLB, VTP) in the input's own order.

:func:`load_mesh` returns a :class:`toothseg.types.Mesh` whose vertices and
faces are exactly those of the file, in the file's order: nothing is merged,
reordered or dropped (degenerate and duplicate faces and unreferenced vertices
are kept), so labels computed later can be written back index by index.

Two exceptions to "as in the file":

* STL has no vertex list; exactly-equal corner positions are merged and the
  vertex order is the order of first occurrence in the file's corner stream.
* Polygons with more than three corners are fan-triangulated in place
  (polygon ``[a, b, c, d]`` becomes ``[a, b, c], [a, c, d]`` at its position
  in the face list).

trimesh does the parsing of STL, PLY and GLB (its low-level loaders, no
processing).  OBJ and OFF are read by small numpy readers here, because
trimesh's OBJ loader splits objects / materials and drops unreferenced
vertices, and its OFF loader moves triangles ahead of quads.  VTP (VTK XML
PolyData, what MeshSegNet and Mesh_Labeler write) is read here too, with the
standard library's XML parser: meshio reads VTU and legacy VTK but not VTP.
Its polygons (then triangle strips, as VTK numbers cells) become the faces;
vertex and line cells are not faces and are skipped.

Every problem with the input becomes a :class:`toothseg.errors.ToothSegError`
with a one-line message; no raw parser exception escapes.
"""

from __future__ import annotations

import io
import json
import re
import struct
import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np

from toothseg.errors import (
    InvalidMeshError,
    MeshFormatError,
    MeshTooLargeError,
    ToothSegError,
    UnsupportedFormatError,
)
from toothseg.types import Mesh

_TRIMESH_LOCK = threading.Lock()


def _import_trimesh() -> None:
    """Import trimesh's loaders once, under a lock.

    trimesh imports its exchange modules lazily; two threads loading files at the
    same time can see a half-initialised module (``cannot import name
    '_ply_exporters' from partially initialized module``).  Every loader calls this
    first, so the first import happens in one thread only.
    """
    with _TRIMESH_LOCK:
        import trimesh  # noqa: F401
        import trimesh.exchange.gltf  # noqa: F401
        import trimesh.exchange.ply  # noqa: F401
        import trimesh.exchange.stl  # noqa: F401

__all__ = ["SUPPORTED_FORMATS", "load_mesh", "row_hash", "sniff_format"]

SUPPORTED_FORMATS: tuple[str, ...] = ("stl", "ply", "obj", "off", "glb", "vtp")

_AS_IN_FILE = "as in the file"
_STL_ORDER = (
    "STL has no vertex list: exactly-equal corner positions were merged and vertices "
    "are numbered in order of first occurrence in the file's triangle corners"
)
_MAX_MSG = 300


def _one_line(text: object) -> str:
    """First line of ``text``, shortened, for exception messages."""
    s = str(text).strip().splitlines()
    line = s[0] if s else ""
    return line if len(line) <= _MAX_MSG else line[: _MAX_MSG - 3] + "..."


def _normalise_type(file_type: str) -> str:
    ft = file_type.strip().lower().lstrip(".")
    if ft not in SUPPORTED_FORMATS:
        raise UnsupportedFormatError(
            f"unsupported mesh format {file_type!r}; supported: {', '.join(SUPPORTED_FORMATS)}"
        )
    return ft


# --------------------------------------------------------------------------- sniffing


def _strip_leading_comments(data: bytes) -> bytes:
    """Skip leading whitespace and ``#`` comment lines (OFF / OBJ)."""
    pos = 0
    n = min(len(data), 1 << 16)
    while pos < n:
        while pos < n and data[pos : pos + 1].isspace():
            pos += 1
        if data[pos : pos + 1] == b"#":
            nl = data.find(b"\n", pos)
            if nl < 0:
                return b""
            pos = nl + 1
        else:
            break
    return data[pos:]


def _binary_stl_size_ok(data: bytes) -> bool:
    if len(data) < 84:
        return False
    (count,) = struct.unpack_from("<I", data, 80)
    return len(data) == 84 + 50 * count


def _looks_ascii_stl(data: bytes) -> bool:
    head = data[:1024]
    return head.lstrip().lower().startswith(b"solid") and b"facet" in head.lower() and b"\x00" not in head


def sniff_format(data: bytes) -> str | None:
    """Guess the mesh format from the content (magic bytes).

    Parameters
    ----------
    data : bytes
        File content.

    Returns
    -------
    str or None
        One of :data:`SUPPORTED_FORMATS`, or ``None`` when the content is not
        recognisable.
    """
    if data.startswith(b"ply\n") or data.startswith(b"ply\r"):
        return "ply"
    if data.startswith(b"glTF"):
        return "glb"
    if _looks_vtp(data):
        return "vtp"
    if _binary_stl_size_ok(data) or _looks_ascii_stl(data):
        return "stl"
    body = _strip_leading_comments(data)
    if re.match(rb"(ST)?C?N?4?OFF\b", body[:16]):
        return "off"
    head = data[: 1 << 16]
    if b"\x00" not in head and re.search(rb"(^|\n)\s*v\s+[-+0-9.eE]", head):
        return "obj"
    return None


# --------------------------------------------------------------------------- helpers


def _check_face_budget(n_faces: int, max_faces: int) -> None:
    if n_faces > max_faces:
        raise MeshTooLargeError(
            f"mesh has {n_faces} faces, more than the limit of max_faces={max_faces}"
        )


def _fan_triangulate(lengths: np.ndarray, flat: np.ndarray) -> np.ndarray:
    """Fan-triangulate polygons in place.

    Parameters
    ----------
    lengths : (p,) int64
        Corner count of each polygon (all >= 3).
    flat : (sum(lengths),) int64
        Concatenated corner indices.

    Returns
    -------
    (sum(lengths - 2), 3) int64
        Triangles ``[c0, ci, ci+1]`` of each polygon, in polygon order.
    """
    lengths = np.asarray(lengths, np.int64)
    if lengths.size and lengths.min() < 3:
        bad = int(np.flatnonzero(lengths < 3)[0])
        raise InvalidMeshError(
            f"face {bad} has {int(lengths[bad])} corners; faces need at least 3"
        )
    if lengths.size and int(lengths.max()) == 3 and int(lengths.min()) == 3:
        return flat.reshape(-1, 3).astype(np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    n_tri = lengths - 2
    poly = np.repeat(np.arange(lengths.size), n_tri)
    # position of each triangle inside its polygon: 0 .. n_tri - 1
    local = np.arange(int(n_tri.sum())) - np.repeat(np.cumsum(n_tri) - n_tri, n_tri)
    s = starts[poly]
    return np.stack([flat[s], flat[s + local + 1], flat[s + local + 2]], axis=1).astype(np.int64)


def _finalize(vertices: np.ndarray, faces: np.ndarray, fmt: str, order: str, max_faces: int) -> Mesh:
    """Validate the parsed arrays and build the :class:`Mesh`."""
    vertices = np.asarray(vertices)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or vertices.shape[0] == 0:
        raise InvalidMeshError(f"{fmt.upper()} file has no vertices")
    if faces.size == 0:
        raise InvalidMeshError(
            f"{fmt.upper()} file is a point cloud ({vertices.shape[0]} vertices, no faces); "
            "expected a triangle mesh"
        )
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise InvalidMeshError(f"faces must be triangles, got an array of shape {faces.shape}")
    _check_face_budget(int(faces.shape[0]), max_faces)
    vertices = vertices.astype(np.float64, copy=False)
    finite = np.isfinite(vertices).all(axis=1)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        raise InvalidMeshError(
            f"{bad.size} vertices have NaN or infinite coordinates (first: vertex {int(bad[0])})"
        )
    if not np.issubdtype(faces.dtype, np.integer):
        if not np.isfinite(faces).all() or (faces != np.round(faces)).any():
            raise InvalidMeshError("face indices are not integers")
    faces = faces.astype(np.int64, copy=False)
    lo, hi = int(faces.min()), int(faces.max())
    n = int(vertices.shape[0])
    if lo < 0:
        raise InvalidMeshError(f"negative face index {lo} (face {int(np.argmin(faces.min(axis=1)))})")
    if hi >= n:
        raise InvalidMeshError(
            f"face index {hi} is out of range for {n} vertices "
            f"(face {int(np.argmax(faces.max(axis=1)))})"
        )
    return Mesh(
        vertices=np.ascontiguousarray(vertices),
        faces=np.ascontiguousarray(faces),
        source_format=fmt,
        vertex_order=order,
    )


# --------------------------------------------------------------------------- STL


def row_hash(rows: np.ndarray) -> np.ndarray:
    """64-bit hash of the bits of each row of three float64 values.

    Parameters
    ----------
    rows : (k, 3) float64, C-contiguous
        Normalise ``-0.0`` first (``rows + 0.0``) if it should equal ``0.0``.

    Returns
    -------
    (k,) uint64
        Equal rows have equal hashes.  Each word is folded (``w ^ (w >> 32)``)
        before the multiply, so coordinates converted from float32 (low 29
        mantissa bits zero) still spread over all 64 bits.
    """
    bits = rows.view(np.uint64)
    h = np.zeros(rows.shape[0], np.uint64)
    for j, mult in enumerate((0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9)):
        w = bits[:, j] ^ (bits[:, j] >> np.uint64(32))
        w *= np.uint64(mult)
        h ^= w ^ (w >> np.uint64(29))
        h *= np.uint64(0xBF58476D1CE4E5B9)
    return h


_STL_RECORD = np.dtype([("normal", "<f4", (3,)), ("corners", "<f4", (3, 3)), ("attr", "<u2")])


def _merge_stl_corners(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge exactly-equal corner positions, numbering by first occurrence.

    One sort of a 64-bit hash of each corner's coordinate bits (no stable
    sort needed: the first occurrence of each group is its smallest index),
    checked exactly against the coordinates; a hash collision falls back to an
    exact ``np.unique`` over the rows' bytes.

    Parameters
    ----------
    corners : (3m, 3) float
        Triangle corners in file order.

    Returns
    -------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    """
    c = np.ascontiguousarray(corners, dtype=np.float64) + 0.0  # -0.0 -> 0.0
    k = c.shape[0]
    h = row_hash(c)
    perm = np.argsort(h)
    hs = h[perm]
    new = np.empty(k, bool)
    new[:1] = True
    np.not_equal(hs[1:], hs[:-1], out=new[1:])
    starts = np.flatnonzero(new)
    first = np.minimum.reduceat(perm, starts) if k else np.zeros(0, np.int64)
    inverse = np.empty(k, np.int64)
    inverse[perm] = np.cumsum(new) - 1
    if not np.array_equal(c[first[inverse]], c):  # hash collision: exact fallback
        rows = c.view(np.dtype((np.void, c.dtype.itemsize * 3))).ravel()
        _, first, inverse = np.unique(rows, return_index=True, return_inverse=True)
        inverse = inverse.ravel()
    # renumber groups by first occurrence in the corner stream
    is_first = np.zeros(k, bool)
    is_first[first] = True
    rank = np.cumsum(is_first) - 1
    vertices = c[is_first]
    faces = rank[first[inverse]].reshape(-1, 3)
    return vertices, faces


def _load_stl(data: bytes, max_faces: int) -> Mesh:
    if _looks_ascii_stl(data) and not _binary_stl_size_ok(data):
        _import_trimesh()
        from trimesh.exchange import stl

        n_est = data.lower().count(b"endfacet")
        _check_face_budget(n_est, max_faces)
        if n_est == 0:
            raise InvalidMeshError("ASCII STL file has no facets")
        loaded = stl.load_stl_ascii(io.BytesIO(data))
        # trimesh may read several solids; concatenate in file order
        if isinstance(loaded, list):
            corners = np.concatenate([np.asarray(d["vertices"]) for d in loaded])
        else:
            corners = np.asarray(loaded["vertices"])
        if corners.shape[0] != 3 * n_est:
            raise MeshFormatError(
                f"ASCII STL is truncated or malformed: {n_est} facets but {corners.shape[0]} corners"
            )
    else:
        if len(data) < 84:
            raise MeshFormatError(
                f"binary STL is truncated: {len(data)} bytes, the header alone needs 84"
            )
        (count,) = struct.unpack_from("<I", data, 80)
        _check_face_budget(int(count), max_faces)
        expected = 84 + 50 * int(count)
        if len(data) < expected:
            raise MeshFormatError(
                f"binary STL is truncated: header declares {count} triangles "
                f"({expected} bytes) but the file has {len(data)} bytes"
            )
        if count == 0:
            raise InvalidMeshError("binary STL declares 0 triangles")
        records = np.frombuffer(data, dtype=_STL_RECORD, count=int(count), offset=84)
        corners = records["corners"].reshape(-1, 3)
    if not np.isfinite(corners).all():
        bad = int(np.flatnonzero(~np.isfinite(corners).all(axis=1))[0]) // 3
        raise InvalidMeshError(f"STL has NaN or infinite coordinates (first: triangle {bad})")
    vertices, faces = _merge_stl_corners(corners)
    return _finalize(vertices, faces, "stl", _STL_ORDER, max_faces)


# --------------------------------------------------------------------------- PLY


_PLY_ELEMENT = re.compile(rb"^element\s+(\S+)\s+(\d+)\s*$", re.MULTILINE)


def _ply_header(data: bytes) -> tuple[dict[str, int], bytes]:
    if not (data.startswith(b"ply\n") or data.startswith(b"ply\r")):
        raise MeshFormatError("not a PLY file: PLY files start with the magic line 'ply'")
    end = data.find(b"end_header")
    if end < 0:
        raise MeshFormatError("PLY header is truncated: no 'end_header' line")
    header = data[:end].replace(b"\r\n", b"\n")
    counts = {m.group(1).decode("ascii", "replace"): int(m.group(2)) for m in _PLY_ELEMENT.finditer(header)}
    fmt = re.search(rb"^format\s+(\S+)", header, re.MULTILINE)
    return counts, fmt.group(1) if fmt else b""


def _ply_polygons(raw: object) -> tuple[np.ndarray, np.ndarray]:
    """Corner counts and flat indices from trimesh's raw ``vertex_indices``."""
    if isinstance(raw, np.ndarray) and raw.dtype.names and "f1" in raw.dtype.names:
        idx = np.asarray(raw["f1"])
        if idx.dtype != object:
            idx = idx.reshape(len(raw), -1)
            return np.full(idx.shape[0], idx.shape[1], np.int64), idx.ravel().astype(np.int64)
        raw = idx
    arr = np.asarray(raw)
    if arr.dtype != object and arr.ndim == 2:
        return np.full(arr.shape[0], arr.shape[1], np.int64), arr.ravel().astype(np.int64)
    items = [np.asarray(a, dtype=np.int64).ravel() for a in arr.ravel()]
    lengths = np.array([a.size for a in items], np.int64)
    flat = np.concatenate(items) if items else np.zeros(0, np.int64)
    return lengths, flat


def _load_ply(data: bytes, max_faces: int) -> Mesh:
    _import_trimesh()
    from trimesh.exchange import ply

    counts, encoding = _ply_header(data)
    n_faces_declared = counts.get("face", 0)
    n_vertices_declared = counts.get("vertex", 0)
    _check_face_budget(n_faces_declared, max_faces)
    if n_vertices_declared == 0:
        raise InvalidMeshError("PLY file has no vertices")
    if n_faces_declared == 0:
        raise InvalidMeshError(
            f"PLY file is a point cloud ({n_vertices_declared} vertices, no faces); "
            "expected a triangle mesh"
        )
    try:
        # fix_texture=False: with per-face (per-corner) ``texcoord`` trimesh would
        # otherwise split vertices along UV seams, changing the vertex list
        loaded = ply.load_ply(
            io.BytesIO(data), fix_texture=False, prefer_color=None, skip_materials=True
        )
    except (ValueError, IndexError, TypeError, KeyError, struct.error) as exc:
        msg = _one_line(exc)
        if "length" in msg.lower() or "size" in msg.lower() or "buffer" in msg.lower():
            raise MeshFormatError(
                f"PLY file is truncated or malformed ({encoding.decode('ascii', 'replace')}): {msg}"
            ) from None
        raise
    raw = loaded.get("metadata", {}).get("_ply_raw", {})
    vertices = np.asarray(loaded.get("vertices", np.zeros((0, 3))))
    if vertices.shape[0] != n_vertices_declared:
        raise MeshFormatError(
            f"PLY file is truncated: header declares {n_vertices_declared} vertices, "
            f"{vertices.shape[0]} were read"
        )
    face_el = raw.get("face", {}) if isinstance(raw, dict) else {}
    face_data = face_el.get("data") if isinstance(face_el, dict) else None
    if face_data is None:
        raise MeshFormatError("PLY face element could not be read")
    if isinstance(face_data, dict):
        key = next((k for k in face_data if "vertex_ind" in k), None)
        polys = face_data[key] if key else None
    elif face_data.dtype.names:
        key = next((k for k in face_data.dtype.names if "vertex_ind" in k), None)
        polys = face_data[key] if key else None
    else:
        polys = None
    if polys is None:
        raise MeshFormatError("PLY face element has no 'vertex_indices' list property")
    lengths, flat = _ply_polygons(polys)
    if lengths.size != n_faces_declared or (lengths.size and lengths.min() == 0):
        read = int((lengths > 0).sum())
        raise MeshFormatError(
            f"PLY file is truncated: header declares {n_faces_declared} faces, {read} were read"
        )
    faces = _fan_triangulate(lengths, flat)
    order = _AS_IN_FILE if lengths.max() == 3 else _AS_IN_FILE + "; polygons fan-triangulated in place"
    return _finalize(vertices, faces, "ply", order, max_faces)


# --------------------------------------------------------------------------- OBJ / OFF


def _decode_text(data: bytes, fmt: str) -> str:
    if b"\x00" in data[: 1 << 16]:
        raise MeshFormatError(f"{fmt.upper()} files are text, but this content is binary")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return data.decode("latin-1")


def _floats(lines: list[str], width: int, what: str) -> np.ndarray:
    """Parse ``lines`` of whitespace-separated numbers, keeping ``width`` columns."""
    tokens = " ".join(lines).split()
    if len(tokens) % len(lines) == 0 and len(tokens) // len(lines) >= width:
        arr = np.array(tokens, dtype=np.float64).reshape(len(lines), -1)
    else:  # ragged rows (optional colours / weights on some lines)
        rows = [ln.split() for ln in lines]
        if min(len(r) for r in rows) < width:
            raise MeshFormatError(f"{what}: a line has fewer than {width} numbers")
        arr = np.array([r[:width] for r in rows], dtype=np.float64)
    return arr[:, :width]


def _load_obj(data: bytes, max_faces: int) -> Mesh:
    text = _decode_text(data, "obj")
    lines = text.splitlines()
    kinds = np.array([ln[:2] for ln in lines])
    is_v = (kinds == "v ") | (kinds == "v\t")
    is_f = (kinds == "f ") | (kinds == "f\t")
    n_f_lines = int(is_f.sum())
    _check_face_budget(n_f_lines, max_faces)
    if not is_v.any():
        raise MeshFormatError("OBJ file has no 'v' vertex lines")
    v_lines = [lines[i][2:] for i in np.flatnonzero(is_v)]
    vertices = _floats(v_lines, 3, "OBJ vertex")
    if n_f_lines == 0:
        return _finalize(vertices, np.zeros((0, 3), np.int64), "obj", _AS_IN_FILE, max_faces)
    f_idx = np.flatnonzero(is_f)
    # vertex count seen before each face line, for negative (relative) indices
    n_before = np.cumsum(is_v)[f_idx]
    f_text = [lines[i][2:].split("#", 1)[0] for i in f_idx]
    joined = re.sub(r"/\S*", "", "\n".join(f_text))
    rows = joined.split("\n")
    tokens = joined.split()
    if len(tokens) == 3 * len(rows):
        lengths = np.full(len(rows), 3, np.int64)
    else:
        lengths = np.array([len(r.split()) for r in rows], np.int64)
    try:
        idx = np.array(tokens, dtype=np.int64)
    except ValueError:
        raise MeshFormatError("OBJ face line has a non-integer vertex index") from None
    if (idx == 0).any():
        raise InvalidMeshError("OBJ face index 0 is invalid (OBJ indices start at 1)")
    rel = np.repeat(n_before, lengths)
    idx = np.where(idx > 0, idx - 1, rel + idx)
    faces = _fan_triangulate(lengths, idx)
    order = _AS_IN_FILE if lengths.max() == 3 else _AS_IN_FILE + "; polygons fan-triangulated in place"
    return _finalize(vertices, faces, "obj", order, max_faces)


def _load_off(data: bytes, max_faces: int) -> Mesh:
    text = _decode_text(data, "off")
    lines = [ln.split("#", 1)[0].strip() for ln in text.splitlines()]
    lines = [ln for ln in lines if ln]
    if not lines or not re.match(r"^(ST)?C?N?4?OFF\b", lines[0]):
        raise MeshFormatError("not an OFF file: OFF files start with the keyword 'OFF'")
    rest = lines[0].split()[1:]  # counts may share the keyword line
    body = lines[1:]
    if not rest:
        if not body:
            raise MeshFormatError("OFF file is truncated: no vertex/face count line")
        rest = body[0].split()
        body = body[1:]
    try:
        n_v, n_f = int(rest[0]), int(rest[1])
    except (ValueError, IndexError):
        raise MeshFormatError("OFF count line must be 'n_vertices n_faces n_edges'") from None
    _check_face_budget(n_f, max_faces)
    if n_v <= 0:
        raise InvalidMeshError("OFF file has no vertices")
    if n_f <= 0:
        raise InvalidMeshError(
            f"OFF file is a point cloud ({n_v} vertices, no faces); expected a triangle mesh"
        )
    if len(body) < n_v + n_f:
        raise MeshFormatError(
            f"OFF file is truncated: header declares {n_v} vertices and {n_f} faces, "
            f"the file has {len(body)} data lines"
        )
    vertices = _floats(body[:n_v], 3, "OFF vertex")
    f_lines = body[n_v : n_v + n_f]
    tokens = " ".join(f_lines).split()
    try:
        if len(tokens) == 4 * n_f:
            arr = np.array(tokens, dtype=np.int64).reshape(n_f, 4)
            lengths, flat = arr[:, 0], arr[:, 1:].ravel()
            if (lengths != 3).any():
                raise MeshFormatError("OFF face line's corner count does not match its indices")
        else:
            rows = [ln.split() for ln in f_lines]
            lengths = np.array([int(r[0]) for r in rows], np.int64)
            if (lengths < 0).any() or any(len(r) < 1 + k for r, k in zip(rows, lengths, strict=True)):
                raise MeshFormatError("OFF face line has fewer indices than its corner count")
            flat = np.array([t for r, k in zip(rows, lengths, strict=True) for t in r[1 : 1 + k]], np.int64)
    except ValueError as exc:
        if isinstance(exc, ToothSegError):
            raise
        raise MeshFormatError("OFF face line has a non-integer vertex index") from None
    faces = _fan_triangulate(lengths, flat)
    order = _AS_IN_FILE if lengths.max() == 3 else _AS_IN_FILE + "; polygons fan-triangulated in place"
    return _finalize(vertices, faces, "off", order, max_faces)


# --------------------------------------------------------------------------- GLB


def _glb_face_count(data: bytes) -> int:
    """Triangle count declared in the GLB JSON chunk (for the size check)."""
    if len(data) < 20:
        raise MeshFormatError(f"GLB file is truncated: {len(data)} bytes")
    magic, _version, length = struct.unpack_from("<4sII", data, 0)
    if magic != b"glTF":
        raise MeshFormatError("not a GLB file: GLB files start with the magic bytes 'glTF'")
    if len(data) < length:
        raise MeshFormatError(f"GLB file is truncated: header declares {length} bytes, got {len(data)}")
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
                if "indices" in prim:
                    total += int(accessors[prim["indices"]]["count"]) // 3
                elif "POSITION" in prim.get("attributes", {}):
                    total += int(accessors[prim["attributes"]["POSITION"]]["count"]) // 3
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
    faces = np.concatenate([np.asarray(m.faces, np.int64) + o for m, o in zip(meshes, offsets, strict=True)])
    order = _AS_IN_FILE if len(meshes) == 1 else _AS_IN_FILE + "; meshes concatenated in scene-node order"
    return _finalize(vertices, faces, "glb", order, max_faces)


# --------------------------------------------------------------------------- VTP


_VTK_DTYPES = {
    "Int8": "i1", "UInt8": "u1", "Int16": "i2", "UInt16": "u2", "Int32": "i4", "UInt32": "u4",
    "Int64": "i8", "UInt64": "u8", "Float32": "f4", "Float64": "f8",
}


def _looks_vtp(data: bytes) -> bool:
    head = data[:4096].lstrip()
    if not (head.startswith(b"<?xml") or head.startswith(b"<VTKFile")):
        return False
    m = re.search(rb"<VTKFile\b[^>]*\btype\s*=\s*[\"']([A-Za-z]+)[\"']", head)
    return m is not None and m.group(1) == b"PolyData"


class _VtpArrays:
    """Decoder of the ``DataArray`` elements of one VTK XML file.

    Parameters
    ----------
    root : xml.etree.ElementTree.Element
        The ``VTKFile`` element.
    appended : bytes
        The content of ``AppendedData`` after its ``_`` marker (raw bytes or base64
        text, as its ``encoding`` says); empty when there is none.
    appended_encoding : str
        ``"raw"`` or ``"base64"``.
    """

    def __init__(self, root: object, appended: bytes, appended_encoding: str) -> None:
        attrib = root.attrib  # type: ignore[attr-defined]
        self.order = ">" if attrib.get("byte_order", "LittleEndian") == "BigEndian" else "<"
        header = attrib.get("header_type", "UInt32")
        if header not in ("UInt32", "UInt64"):
            raise MeshFormatError(f"VTP header_type {header!r} is not UInt32 or UInt64")
        self.header = np.dtype(self.order + _VTK_DTYPES[header])
        comp = attrib.get("compressor", "")
        self.decompress: Callable[..., bytes] | None
        if comp in ("", "vtkZLibDataCompressor"):
            import zlib

            self.decompress = zlib.decompress if comp else None
        elif comp == "vtkLZMADataCompressor":
            import lzma

            self.decompress = lzma.decompress
        else:
            raise UnsupportedFormatError(
                f"VTP compressor {comp!r} is not supported (use zlib, LZMA or no compression)"
            )
        self.appended = appended
        self.appended_encoding = appended_encoding

    # binary layout: [header][data] uncompressed, [nblocks, blocksize, lastsize,
    # csize * nblocks][compressed blocks] compressed; in base64 the header and the data
    # may be encoded separately (VTK does so) or as one stream

    @staticmethod
    def _b64(text: bytes) -> bytes:
        import base64
        import binascii

        try:
            return base64.b64decode(text, validate=False)
        except (binascii.Error, ValueError) as exc:
            raise MeshFormatError(f"VTP array is not valid base64: {_one_line(exc)}") from None

    def _header_from_b64(self, text: bytes, n_words: int) -> tuple[np.ndarray, int]:
        """Header words and the base64 characters they use (encoded alone or not)."""
        hs = self.header.itemsize
        n_chars = 4 * -(-n_words * hs // 3)
        chunk = text[:n_chars]
        if len(chunk) < n_chars:
            raise MeshFormatError("VTP array is truncated (header)")
        if (n_words * hs) % 3 and not chunk.endswith(b"="):
            # encoded as one stream with the data: the last characters are shared
            return np.frombuffer(self._b64(text[: n_chars + 4])[: n_words * hs], self.header), 0
        # encoded alone (VTK's way), or ending on a 3-byte boundary (both read the same)
        return np.frombuffer(self._b64(chunk)[: n_words * hs], self.header), n_chars

    def _binary(self, text_or_raw: bytes, encoded: bool) -> bytes:
        """The (decompressed) payload bytes of one binary array."""
        hs = self.header.itemsize
        if self.decompress is None:
            if encoded:
                (nbytes,), used = self._header_from_b64(text_or_raw, 1)
                nbytes = int(nbytes)
                if used:
                    payload = self._b64(text_or_raw[used : used + 4 * -(-nbytes // 3)])
                else:
                    payload = self._b64(text_or_raw[: 4 * -(-(hs + nbytes) // 3)])[hs:]
            else:
                if len(text_or_raw) < hs:
                    raise MeshFormatError("VTP array is truncated (header)")
                nbytes = int(np.frombuffer(text_or_raw[:hs], self.header)[0])
                payload = text_or_raw[hs : hs + nbytes]
            if len(payload) < nbytes:
                raise MeshFormatError(f"VTP array is truncated: {nbytes} bytes declared, {len(payload)} read")
            return payload[:nbytes]
        # compressed
        if encoded:
            (nblocks,), _ = self._header_from_b64(text_or_raw, 1)
            words, used = self._header_from_b64(text_or_raw, 3 + int(nblocks))
            csizes = words[3:].astype(np.int64)
            total = int(csizes.sum())
            if used:
                blob = self._b64(text_or_raw[used : used + 4 * -(-total // 3)])
            else:
                hbytes = (3 + int(nblocks)) * hs
                blob = self._b64(text_or_raw[: 4 * -(-(hbytes + total) // 3)])[hbytes:]
        else:
            if len(text_or_raw) < 3 * hs:
                raise MeshFormatError("VTP array is truncated (header)")
            nblocks = int(np.frombuffer(text_or_raw[:hs], self.header)[0])
            hbytes = (3 + nblocks) * hs
            words = np.frombuffer(text_or_raw[:hbytes], self.header)
            csizes = words[3:].astype(np.int64)
            total = int(csizes.sum())
            blob = text_or_raw[hbytes : hbytes + total]
        if len(blob) < total:
            raise MeshFormatError("VTP array is truncated (compressed data)")
        out, pos = [], 0
        for size in csizes.tolist():
            out.append(self.decompress(blob[pos : pos + size]))
            pos += size
        return b"".join(out)

    def read(self, el: object, what: str) -> np.ndarray:
        """Decode one ``DataArray`` element into a 1-D array (components flattened)."""
        attrib = el.attrib  # type: ignore[attr-defined]
        vtype = attrib.get("type", "")
        if vtype not in _VTK_DTYPES:
            raise MeshFormatError(f"VTP {what} array has unsupported type {vtype!r}")
        dtype = np.dtype(self.order + _VTK_DTYPES[vtype])
        fmt = attrib.get("format", "ascii")
        if fmt == "ascii":
            text = (el.text or "").split()  # type: ignore[attr-defined]
            try:
                return np.array(text, dtype=np.float64 if dtype.kind == "f" else np.int64)
            except ValueError:
                raise MeshFormatError(f"VTP {what} array has a non-numeric value") from None
        if fmt == "binary":
            raw = self._binary("".join((el.text or "").split()).encode("ascii"), encoded=True)  # type: ignore[attr-defined]
        elif fmt == "appended":
            try:
                offset = int(attrib["offset"])
            except (KeyError, ValueError):
                raise MeshFormatError(f"VTP {what} array has no valid 'offset'") from None
            if not self.appended or offset < 0 or offset >= len(self.appended):
                raise MeshFormatError(f"VTP {what} array points outside the appended data")
            raw = self._binary(self.appended[offset:], encoded=self.appended_encoding == "base64")
        else:
            raise MeshFormatError(f"VTP {what} array has unknown format {fmt!r}")
        if len(raw) % dtype.itemsize:
            raise MeshFormatError(f"VTP {what} array length is not a multiple of its type size")
        return np.frombuffer(raw, dtype)


def _vtp_split(data: bytes) -> tuple[bytes, bytes, str]:
    """XML part, appended data (after ``_``) and its encoding."""
    start = data.find(b"<AppendedData")
    if start < 0:
        return data, b"", "raw"
    tag_end = data.find(b">", start)
    marker = data.find(b"_", tag_end)
    if tag_end < 0 or marker < 0:
        raise MeshFormatError("VTP AppendedData has no '_' marker")
    m = re.search(rb"encoding\s*=\s*[\"'](\w+)[\"']", data[start:tag_end])
    encoding = m.group(1).decode() if m else "raw"
    if encoding not in ("raw", "base64"):
        raise MeshFormatError(f"VTP AppendedData encoding {encoding!r} is not raw or base64")
    end = data.rfind(b"</AppendedData>")
    body = data[marker + 1 : end if end > marker else len(data)]
    if encoding == "base64":
        body = body.rstrip()  # offsets count from the first character after '_'

    return data[:start] + b"</VTKFile>\n", body, encoding


def _vtp_cells(arrays: _VtpArrays, el: object, n_cells: int, what: str) -> tuple[np.ndarray, np.ndarray]:
    """Corner counts and flat corner indices of a ``Polys`` / ``Strips`` element."""
    conn = off = None
    for da in el.findall("DataArray"):  # type: ignore[attr-defined]
        name = da.attrib.get("Name")
        if name == "connectivity":
            conn = arrays.read(da, f"{what} connectivity")
        elif name == "offsets":
            off = arrays.read(da, f"{what} offsets")
    if conn is None or off is None:
        raise MeshFormatError(f"VTP {what} needs 'connectivity' and 'offsets' arrays")
    conn = conn.astype(np.int64)
    off = off.astype(np.int64)
    if off.size == n_cells + 1 and off.size and off[0] == 0:
        off = off[1:]  # offsets written with their leading 0
    if off.size != n_cells:
        raise MeshFormatError(
            f"VTP {what}: {n_cells} cells declared, {off.size} offsets read"
        )
    if n_cells == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    lengths = np.diff(np.concatenate([[0], off]))
    if (lengths < 0).any() or int(off[-1]) != conn.size:
        raise MeshFormatError(
            f"VTP {what}: offsets do not match the {conn.size} connectivity entries"
        )
    return lengths, conn


def _strips_to_triangles(lengths: np.ndarray, flat: np.ndarray) -> np.ndarray:
    """Triangle strips -> triangles in strip order, every other one flipped (VTK's rule)."""
    tris = []
    pos = 0
    for k in lengths.tolist():
        s = flat[pos : pos + k]
        pos += k
        if k < 3:
            raise InvalidMeshError(f"VTP triangle strip has {k} points; strips need at least 3")
        t = np.stack([s[:-2], s[1:-1], s[2:]], axis=1)
        t[1::2] = t[1::2][:, [1, 0, 2]]
        tris.append(t)
    return np.concatenate(tris) if tris else np.zeros((0, 3), np.int64)


def _load_vtp(data: bytes, max_faces: int) -> Mesh:
    import xml.etree.ElementTree as ET

    xml_part, appended, encoding = _vtp_split(data)
    try:
        root = ET.fromstring(xml_part)
    except ET.ParseError as exc:
        raise MeshFormatError(f"VTP file is not well-formed XML: {_one_line(exc)}") from None
    if root.tag != "VTKFile":
        raise MeshFormatError(f"not a VTP file: the root element is <{root.tag}>, not <VTKFile>")
    if root.attrib.get("type") != "PolyData":
        raise MeshFormatError(
            f"VTKFile type is {root.attrib.get('type')!r}; only PolyData (.vtp) is supported"
        )
    pieces = root.findall("PolyData/Piece")
    if not pieces:
        raise InvalidMeshError("VTP file has no PolyData Piece")

    def count(piece: object, key: str) -> int:
        try:
            return int(piece.attrib.get(key, "0"))  # type: ignore[attr-defined]
        except ValueError:
            raise MeshFormatError(f"VTP Piece attribute {key} is not an integer") from None

    _check_face_budget(sum(count(p, "NumberOfPolys") + count(p, "NumberOfStrips") for p in pieces), max_faces)
    arrays = _VtpArrays(root, appended, encoding)
    all_v, all_f, base, kinds = [], [], 0, set()
    for piece in pieces:
        n_points = count(piece, "NumberOfPoints")
        pts_el = piece.find("Points/DataArray")
        if n_points == 0 or pts_el is None:
            raise InvalidMeshError("VTP file has no points")
        pts = arrays.read(pts_el, "Points")
        if pts.size != 3 * n_points:
            raise MeshFormatError(
                f"VTP Points: header declares {n_points} points, {pts.size // 3} were read"
            )
        all_v.append(pts.astype(np.float64).reshape(n_points, 3))
        piece_faces = []
        for tag, key in (("Polys", "NumberOfPolys"), ("Strips", "NumberOfStrips")):
            n_cells = count(piece, key)
            el = piece.find(tag)
            if n_cells == 0:
                continue
            if el is None:
                raise MeshFormatError(f"VTP Piece declares {n_cells} {tag} but has no <{tag}>")
            lengths, flat = _vtp_cells(arrays, el, n_cells, tag)
            if tag == "Polys":
                piece_faces.append(_fan_triangulate(lengths, flat))
                if lengths.size and lengths.max() > 3:
                    kinds.add("polygons fan-triangulated in place")
            else:
                piece_faces.append(_strips_to_triangles(lengths, flat))
                kinds.add("triangle strips split into triangles after the polygons")
        if piece_faces:
            f = np.concatenate(piece_faces)
            if f.size and (f.min() < 0 or f.max() >= n_points):
                raise InvalidMeshError(
                    f"VTP face index {int(f.max() if f.max() >= n_points else f.min())} is out of "
                    f"range for {n_points} points"
                )
            all_f.append(f + base)
        base += n_points
    vertices = np.concatenate(all_v)
    faces = np.concatenate(all_f) if all_f else np.zeros((0, 3), np.int64)
    if len(pieces) > 1:
        kinds.add("pieces concatenated in file order")
    order = "; ".join([_AS_IN_FILE, *sorted(kinds)])
    return _finalize(vertices, faces, "vtp", order, max_faces)


_LOADERS = {"stl": _load_stl, "ply": _load_ply, "obj": _load_obj, "off": _load_off, "glb": _load_glb,
            "vtp": _load_vtp}


# --------------------------------------------------------------------------- public


def load_mesh(
    source: str | Path | bytes | bytearray | memoryview,
    file_type: str | None = None,
    max_faces: int = 2_000_000,
) -> Mesh:
    """Load a triangle mesh, keeping the file's vertex and face order.

    Parameters
    ----------
    source : str, Path or bytes
        Path to a ``.stl``, ``.ply``, ``.obj``, ``.off``, ``.glb`` or ``.vtp`` file,
        or the file content.
    file_type : str, optional
        Format name (``"stl"``, ``".ply"``, ...).  Overrides the extension; for
        bytes it is sniffed from the magic bytes when omitted.
    max_faces : int
        Largest accepted number of (triangulated) faces.  Checked from the
        header before parsing where the format declares it.

    Returns
    -------
    Mesh
        ``vertices (n, 3) float64`` and ``faces (m, 3) int64`` in file order
        (for STL: merged positions numbered by first occurrence, see
        ``Mesh.vertex_order``).

    Raises
    ------
    UnsupportedFormatError
        Unknown extension / ``file_type``, or bytes whose format cannot be sniffed.
    MeshFormatError
        Empty, truncated or malformed file, or content that does not match the
        declared format.
    InvalidMeshError
        NaN / inf coordinates, negative or out-of-range face indices, point cloud.
    MeshTooLargeError
        More than ``max_faces`` faces.
    """
    if max_faces < 1:
        raise ValueError(f"max_faces must be positive, got {max_faces}")
    name = "input"
    if isinstance(source, (bytes, bytearray, memoryview)):
        data = bytes(source)
        declared = _normalise_type(file_type) if file_type else None
    elif isinstance(source, (str, Path)):
        path = Path(source)
        name = path.name
        if file_type:
            declared = _normalise_type(file_type)
        else:
            ext = path.suffix.lower().lstrip(".")
            if ext not in SUPPORTED_FORMATS:
                raise UnsupportedFormatError(
                    f"unsupported file extension {path.suffix or '(none)'!r} of {name!r}; "
                    f"supported: {', '.join(SUPPORTED_FORMATS)}"
                )
            declared = ext
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise MeshFormatError(f"cannot read {name!r}: {exc.strerror or _one_line(exc)}") from None
    else:
        raise TypeError(f"source must be a path or bytes, not {type(source).__name__}")

    if len(data) == 0 or not data.strip():
        raise MeshFormatError(f"{name} is empty")
    sniffed = sniff_format(data)
    if declared is None:
        if sniffed is None:
            raise UnsupportedFormatError(
                "cannot tell the mesh format from the content; pass file_type "
                f"(one of {', '.join(SUPPORTED_FORMATS)})"
            )
        declared = sniffed
    elif sniffed is not None and sniffed != declared:
        raise MeshFormatError(
            f"{name} content looks like {sniffed.upper()}, not {declared.upper()} as its "
            "extension / file_type says"
        )
    try:
        return _LOADERS[declared](data, max_faces)
    except ToothSegError:
        raise
    except MemoryError:
        raise MeshTooLargeError(f"{name}: not enough memory to load this mesh") from None
    except Exception as exc:  # any parser failure of a malformed file
        raise MeshFormatError(
            f"cannot parse {name} as {declared.upper()}: {type(exc).__name__}: {_one_line(exc)}"
        ) from None
