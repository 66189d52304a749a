"""What the API checks of an upload before queueing it, in bounded memory.

The API never parses a scan whole: that is the worker's job (an invalid mesh then fails
the job with the same problem document the parser's error gives).  :func:`inspect_upload`
reads the streamed file from disk and

- sniffs the format from the content and refuses content that does not match the
  extension (the same rule as :func:`toothseg.mesh_io.load_mesh`);
- counts the **triangles** the parser will produce, from the header where the format
  declares them exactly (binary STL, glTF accessors) and otherwise with a streaming scan
  that counts the corners of every polygon (OBJ ``f`` lines, OFF / PLY face lists), so a
  single face line with 900k corners is 899,998 triangles, not one face;
- refuses more than ``max_faces`` triangles with 422 ``mesh-too-large`` as soon as the
  count crosses the limit.

Memory is bounded by :data:`CHUNK` and :data:`MAX_LINE` whatever the file holds; lines
longer than :data:`MAX_LINE` are refused (no scan has them).  Error messages name the
user's file, never the temporary one.
"""

from __future__ import annotations

import json
import re
import struct
from pathlib import Path
from typing import IO, Any

import numpy as np

from service.problems import ProblemError

#: read size of the streaming scans (bytes)
CHUNK = 1 << 20
#: longest text line accepted (bytes): a face line of 16 MiB has millions of corners
MAX_LINE = 16 << 20
#: largest PLY header / GLB JSON chunk read (bytes)
MAX_HEADER = 1 << 16
MAX_GLB_JSON = 64 << 20

_PLY_TYPES = {
    "char": 1, "int8": 1, "uchar": 1, "uint8": 1, "short": 2, "int16": 2, "ushort": 2, "uint16": 2,
    "int": 4, "int32": 4, "uint": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8,
}
_NP_INT = {1: "u1", 2: "u2", 4: "u4"}


def _bad(name: str, detail: str, code: str = "mesh-format") -> ProblemError:
    title = {"mesh-format": "MeshFormatError", "invalid-mesh": "InvalidMeshError",
             "mesh-too-large": "MeshTooLargeError"}.get(code)
    return ProblemError(422, f"{name}: {detail}", code=code, title=title)


class _Budget:
    """Running triangle count that fails as soon as it passes ``max_faces``."""

    def __init__(self, name: str, max_faces: int) -> None:
        self.name, self.max_faces, self.n = name, max_faces, 0

    def add(self, n: int) -> None:
        self.n += n
        if self.n > self.max_faces:
            raise too_many(self.name, self.n, self.max_faces, at_least=True)


def too_many(name: str, n: int, max_faces: int, at_least: bool = False) -> ProblemError:
    return _bad(
        name,
        f"mesh has {'at least ' if at_least else ''}{n} triangles, more than the limit of "
        f"max_faces={max_faces}",
        code="mesh-too-large",
    )


def _lines(fh: IO[bytes], name: str) -> Any:
    """The file's lines (without the newline), each at most :data:`MAX_LINE` bytes."""
    while True:
        line = fh.readline(MAX_LINE + 1)
        if not line:
            return
        if len(line) > MAX_LINE:
            raise _bad(name, f"a line is longer than {MAX_LINE} bytes; this is not a scan")
        yield line.rstrip(b"\r\n")


def _sniff(head: bytes, size: int) -> str | None:
    """The format of a file that starts with ``head`` and has ``size`` bytes (or None)."""
    from toothseg.mesh_io import sniff_format

    if size >= 84 and size == 84 + 50 * struct.unpack_from("<I", head, 80)[0]:
        return "stl"
    return sniff_format(head)


def inspect_upload(path: str | Path, ext: str, name: str, max_faces: int) -> dict[str, Any]:
    """Check an uploaded scan without parsing it whole.

    Parameters
    ----------
    path : str or Path
        The streamed upload.
    ext : str
        Its format from the file name (one of ``toothseg.mesh_io.SUPPORTED_FORMATS``).
    name : str
        The user's file name, used in every message.
    max_faces : int
        Largest accepted number of triangles.

    Returns
    -------
    dict
        ``{"format": ext, "n_faces": int, "n_vertices": int or None}``: the triangles the
        parser will produce, and the vertex count where the header declares it.

    Raises
    ------
    ProblemError
        422 ``mesh-format`` (empty, wrong magic, content of another format, malformed
        header), ``invalid-mesh`` (no faces), ``mesh-too-large`` (over ``max_faces``).
    """
    path = Path(path)
    size = path.stat().st_size
    with open(path, "rb") as fh:
        head = fh.read(MAX_HEADER)
        if not head.strip():
            raise _bad(name, "the file is empty")
        sniffed = _sniff(head, size)
        if sniffed is not None and sniffed != ext:
            raise _bad(name, f"content looks like {sniffed.upper()}, not {ext.upper()} as its extension says")
        fh.seek(0)
        counter = {"stl": _stl, "ply": _ply, "obj": _obj, "off": _off, "glb": _glb}[ext]
        n_faces, n_vertices = counter(fh, head, size, name, max_faces)
    if n_faces == 0:
        raise _bad(name, "the mesh has no faces (a point cloud?)", code="invalid-mesh")
    return {"format": ext, "n_faces": int(n_faces), "n_vertices": None if n_vertices is None else int(n_vertices)}


# --------------------------------------------------------------------------- STL


def _stl(fh: IO[bytes], head: bytes, size: int, name: str, max_faces: int) -> tuple[int, int | None]:
    if size >= 84:
        (count,) = struct.unpack_from("<I", head, 80)
        if size == 84 + 50 * count:
            if count > max_faces:
                raise too_many(name, count, max_faces)
            return count, None
    if not head.lstrip().lower().startswith(b"solid"):
        raise _bad(name, f"binary STL is truncated or padded: {size} bytes is not 84 + 50 x the declared "
                         "triangle count, and the file is not ASCII STL")
    if b"\x00" in head:
        raise _bad(name, "ASCII STL contains binary bytes")
    budget = _Budget(name, max_faces)
    tail = b""
    token = b"endfacet"
    while True:
        chunk = fh.read(CHUNK)
        if not chunk:
            break
        data = (tail + chunk).lower()
        budget.add(data.count(token))
        # keep the last len(token)-1 bytes so a token split by the chunk border is counted once
        tail = data[-(len(token) - 1):]
    return budget.n, None


# --------------------------------------------------------------------------- PLY


def _ply(fh: IO[bytes], head: bytes, size: int, name: str, max_faces: int) -> tuple[int, int | None]:
    if not (head.startswith(b"ply\n") or head.startswith(b"ply\r")):
        raise _bad(name, "not a PLY file: PLY files start with the magic line 'ply'")
    m = re.search(rb"end_header\r?\n", head)
    if m is None:
        raise _bad(name, f"PLY header has no 'end_header' line within {MAX_HEADER} bytes")
    header = head[: m.end()].decode("latin-1")
    start = m.end()
    fmt = None
    elements: list[dict[str, Any]] = []
    for line in header.splitlines()[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info", "end_header"):
            continue
        if words[0] == "format" and len(words) >= 2:
            fmt = words[1]
        elif words[0] == "element" and len(words) == 3:
            try:
                count = int(words[2])
            except ValueError:
                raise _bad(name, f"PLY element {words[1]!r} has a non-integer count") from None
            if count < 0:
                raise _bad(name, f"PLY element {words[1]!r} has a negative count")
            elements.append({"name": words[1], "count": count, "props": []})
        elif words[0] == "property" and elements:
            elements[-1]["props"].append(words[1:])
        else:
            raise _bad(name, f"PLY header line {line.strip()[:60]!r} is not understood")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise _bad(name, f"PLY format {fmt!r} is not ascii, binary_little_endian or binary_big_endian")
    byname = {e["name"]: e for e in elements}
    n_vertices = byname.get("vertex", {}).get("count")
    face = byname.get("face")
    if face is None or face["count"] == 0:
        return 0, n_vertices
    if face["count"] > max_faces:  # every face is at least one triangle
        raise too_many(name, face["count"], max_faces, at_least=True)
    lists = [i for i, p in enumerate(face["props"]) if p and p[0] == "list"]
    if not lists:
        raise _bad(name, "PLY face element has no list property")
    if fmt == "ascii":
        return _ply_ascii_faces(fh, start, elements, face, name, max_faces), n_vertices
    return _ply_binary_faces(fh, start, size, elements, face, fmt, name, max_faces), n_vertices


def _ply_ascii_faces(
    fh: IO[bytes], start: int, elements: list[dict[str, Any]], face: dict[str, Any], name: str, max_faces: int
) -> int:
    fh.seek(start)
    lines = _lines(fh, name)
    for e in elements:
        if e is face:
            break
        for _ in range(e["count"]):
            if next(lines, None) is None:
                raise _bad(name, f"PLY file is truncated in its {e['name']!r} element")
    budget = _Budget(name, max_faces)
    for _ in range(face["count"]):
        line = next(lines, None)
        if line is None:
            raise _bad(name, "PLY file is truncated in its face element")
        tokens = line.split()
        if not tokens:
            continue
        try:
            k = int(tokens[0])
        except ValueError:
            raise _bad(name, "PLY face line does not start with its corner count") from None
        budget.add(max(0, min(k, len(tokens) - 1) - 2))
    return budget.n


def _scalar_size(prop: list[str], name: str) -> int:
    if len(prop) != 2 or prop[0] not in _PLY_TYPES:
        raise _bad(name, f"PLY property {' '.join(prop)!r} has an unknown type")
    return _PLY_TYPES[prop[0]]


def _ply_binary_faces(
    fh: IO[bytes], start: int, size: int, elements: list[dict[str, Any]], face: dict[str, Any],
    fmt: str, name: str, max_faces: int,
) -> int:
    offset = start
    for e in elements:
        if e is face:
            break
        if any(p and p[0] == "list" for p in e["props"]):
            # an element with lists before the faces: its size is unknown without walking it;
            # the worker's parser checks it.  Bound by the face count instead.
            return int(face["count"])
        offset += e["count"] * sum(_scalar_size(p, name) for p in e["props"])
    if offset > size:
        raise _bad(name, "PLY file is truncated before its face element")
    if len(face["props"]) != 1 or len(face["props"][0]) != 4:
        return int(face["count"])  # faces with extra properties: bounded by the declared count
    _, ctype, itype, _ = face["props"][0]
    if ctype not in _PLY_TYPES or itype not in _PLY_TYPES or _PLY_TYPES[ctype] not in _NP_INT:
        raise _bad(name, "PLY face list has an unknown type")
    csize, isize = _PLY_TYPES[ctype], _PLY_TYPES[itype]
    endian = "<" if fmt == "binary_little_endian" else ">"
    cdtype = np.dtype(endian + _NP_INT[csize])
    n = int(face["count"])
    # fast path: every face has the same corner count k (checked, vectorised, on a memory map)
    fh.seek(offset)
    first = fh.read(csize)
    if len(first) < csize:
        raise _bad(name, "PLY file is truncated in its face element")
    k = int(np.frombuffer(first, cdtype)[0])
    stride = csize + k * isize
    if k >= 3 and offset + n * stride <= size:
        mm = np.memmap(fh, dtype=np.uint8, mode="r", offset=offset, shape=(n * stride,))
        counts = np.ascontiguousarray(mm.reshape(n, stride)[:, :csize]).view(cdtype).ravel()
        same = bool(np.all(counts == k))
        del mm, counts
        if same:
            total = n * (k - 2)
            if total > max_faces:
                raise too_many(name, total, max_faces)
            return total
    # general polygons: walk the records (at most max_faces of them, see _ply)
    budget = _Budget(name, max_faces)
    fh.seek(offset)
    buf = b""
    pos = 0
    for _ in range(n):
        if len(buf) - pos < csize:
            buf = buf[pos:] + fh.read(CHUNK)
            pos = 0
            if len(buf) < csize:
                raise _bad(name, "PLY file is truncated in its face element")
        k = int(np.frombuffer(buf, cdtype, count=1, offset=pos)[0])
        pos += csize + k * isize
        budget.add(max(0, k - 2))
        while pos > len(buf):  # skip the indices, reading on as needed
            more = fh.read(CHUNK)
            if not more:
                raise _bad(name, "PLY file is truncated in its face element")
            pos -= len(buf)
            buf = more
    return budget.n


# --------------------------------------------------------------------------- OBJ, OFF


def _obj(fh: IO[bytes], head: bytes, size: int, name: str, max_faces: int) -> tuple[int, int | None]:
    if b"\x00" in head:
        raise _bad(name, "OBJ files are text, but this content is binary")
    budget = _Budget(name, max_faces)
    n_vertices = 0
    for line in _lines(fh, name):
        s = line.lstrip()
        if s[:2] == b"v " or s[:2] == b"v\t":
            n_vertices += 1
        elif s[:2] == b"f " or s[:2] == b"f\t":
            budget.add(max(0, len(s.split()) - 3))  # "f a b c d" -> 2 triangles
    return budget.n, n_vertices


def _off(fh: IO[bytes], head: bytes, size: int, name: str, max_faces: int) -> tuple[int, int | None]:
    if b"\x00" in head:
        raise _bad(name, "OFF files are text, but this content is binary")

    def tokens() -> Any:
        for line in _lines(fh, name):
            body = line.split(b"#", 1)[0].split()
            if body:
                yield body

    lines = tokens()
    first = next(lines, None)
    if first is None or not re.match(rb"^(ST)?C?N?4?OFF$", first[0]):
        raise _bad(name, "not an OFF file: OFF files start with the keyword 'OFF'")
    counts = first[1:] or next(lines, None)
    try:
        n_v, n_f = int(counts[0]), int(counts[1])  # type: ignore[index]
    except (TypeError, IndexError, ValueError):
        raise _bad(name, "OFF count line must be 'n_vertices n_faces n_edges'") from None
    if n_v < 0 or n_f < 0:
        raise _bad(name, "OFF counts must not be negative")
    if n_f > max_faces:
        raise too_many(name, n_f, max_faces, at_least=True)
    for _ in range(n_v):
        if next(lines, None) is None:
            raise _bad(name, "OFF file is truncated in its vertices")
    budget = _Budget(name, max_faces)
    for _ in range(n_f):
        t = next(lines, None)
        if t is None:
            raise _bad(name, "OFF file is truncated in its faces")
        try:
            k = int(t[0])
        except ValueError:
            raise _bad(name, "OFF face line does not start with its corner count") from None
        budget.add(max(0, min(k, len(t) - 1) - 2))
    return budget.n, n_v


# --------------------------------------------------------------------------- GLB


def _glb(fh: IO[bytes], head: bytes, size: int, name: str, max_faces: int) -> tuple[int, int | None]:
    if len(head) < 20 or head[:4] != b"glTF":
        raise _bad(name, "not a GLB file: GLB files start with the magic bytes 'glTF'")
    _magic, _version, length = struct.unpack_from("<4sII", head, 0)
    if length > size:
        raise _bad(name, f"GLB file is truncated: its header declares {length} bytes, the file has {size}")
    chunk_len, chunk_type = struct.unpack_from("<II", head, 12)
    if chunk_type != 0x4E4F534A or 20 + chunk_len > size or chunk_len > MAX_GLB_JSON:
        raise _bad(name, "GLB file has no valid JSON chunk")
    fh.seek(20)
    try:
        doc = json.loads(fh.read(chunk_len).decode("utf-8"))
        accessors = doc.get("accessors", [])
        views = doc.get("bufferViews", [])
        n_tri, n_vert = 0, 0
        for mesh in doc.get("meshes", []):
            for prim in mesh.get("primitives", []):
                if prim.get("mode", 4) != 4:
                    continue
                pos = accessors[prim["attributes"]["POSITION"]] if "POSITION" in prim.get("attributes", {}) else None
                if pos is not None:
                    n_vert += int(pos["count"])
                acc = accessors[prim["indices"]] if "indices" in prim else pos
                if acc is None:
                    continue
                count = int(acc["count"])
                if count < 0:
                    raise ValueError("negative count")
                view = views[acc["bufferView"]] if "bufferView" in acc else None
                if view is not None and int(view.get("byteLength", 0)) > size:
                    raise ValueError("buffer view larger than the file")
                n_tri += count // 3
                if n_tri > max_faces:
                    raise too_many(name, n_tri, max_faces, at_least=True)
    except ProblemError:
        raise
    except (ValueError, KeyError, IndexError, TypeError, AttributeError):
        raise _bad(name, "GLB JSON chunk is malformed") from None
    return n_tri, n_vert
