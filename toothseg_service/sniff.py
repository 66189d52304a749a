"""What the API checks of an upload before queueing it, in bounded memory.

The API never parses a scan whole: that is the worker's job (an invalid mesh then fails
the job with the same problem document the parser's error gives).  :func:`inspect_upload`
reads the streamed file from disk and

- sniffs the format from the content and refuses content that does not match the
  extension (the same rule as :func:`toothseg.io.mesh_io.load_mesh`);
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

from toothseg.io.glb import gltf_index
from toothseg_jobs.problems import ProblemError

#: read size of the streaming scans (bytes)
CHUNK = 1 << 20
#: longest text line accepted (bytes): a face line of 16 MiB has millions of corners
MAX_LINE = 16 << 20
#: largest PLY header / GLB JSON chunk read (bytes)
MAX_HEADER = 1 << 16
MAX_GLB_JSON = 64 << 20


def _bad(name: str, detail: str, code: str = "mesh-format") -> ProblemError:
    title = {
        "mesh-format": "MeshFormatError",
        "invalid-mesh": "InvalidMeshError",
        "mesh-too-large": "MeshTooLargeError",
    }.get(code)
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


def _sniff(head: bytes, size: int) -> str | None:
    """The format of a file that starts with ``head`` and has ``size`` bytes (or None)."""
    from toothseg.io.mesh_io import sniff_format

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
        Its format from the file name (one of ``toothseg.io.mesh_io.SUPPORTED_FORMATS``).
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
            raise _bad(
                name,
                f"content looks like {sniffed.upper()}, not {ext.upper()} as its extension says",
            )
        fh.seek(0)
        counter = {"stl": _stl, "ply": _ply, "obj": _obj, "off": _off, "glb": _glb, "vtp": _vtp}[
            ext
        ]
        n_faces, n_vertices = counter(fh, head, size, name, max_faces)
    if n_faces == 0:
        raise _bad(name, "the mesh has no faces (a point cloud?)", code="invalid-mesh")
    return {
        "format": ext,
        "n_faces": int(n_faces),
        "n_vertices": None if n_vertices is None else int(n_vertices),
    }


# --------------------------------------------------------------------------- STL


def _stl(
    fh: IO[bytes], head: bytes, size: int, name: str, max_faces: int
) -> tuple[int, int | None]:
    if size >= 84:
        (count,) = struct.unpack_from("<I", head, 80)
        if size == 84 + 50 * count:
            if count > max_faces:
                raise too_many(name, count, max_faces)
            return count, None
    if not head.lstrip().lower().startswith(b"solid"):
        raise _bad(
            name,
            f"binary STL is truncated or padded: {size} bytes is not 84 + 50 x the declared "
            "triangle count, and the file is not ASCII STL",
        )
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
        tail = data[-(len(token) - 1) :]
    return budget.n, None


# --------------------------------------------------------------------------- text lines


def _encoding(fh: IO[bytes]) -> str:
    """The codec :func:`toothseg.io.mesh_io.load_mesh` decodes a text file with: UTF-8 if the whole
    file is valid UTF-8, else Latin-1 (checked in one streaming pass)."""
    import codecs

    fh.seek(0)
    dec = codecs.getincrementaldecoder("utf-8")("strict")
    try:
        while chunk := fh.read(CHUNK):
            dec.decode(chunk)
        dec.decode(b"", final=True)
    except UnicodeDecodeError:
        return "latin-1"
    return "utf-8"


def _text_lines(fh: IO[bytes], name: str, start: int = 0, encoding: str = "utf-8") -> Any:
    """The lines of the text from byte ``start`` on, split as ``str.splitlines`` splits them
    (every Unicode line break, as the parsers do), each at most :data:`MAX_LINE` characters."""
    import codecs

    fh.seek(start)
    dec = codecs.getincrementaldecoder(encoding)("strict")
    carry = ""
    while True:
        chunk = fh.read(CHUNK)
        text = carry + dec.decode(chunk, final=not chunk)
        if not chunk:
            if text:
                yield from text.splitlines()
            return
        parts = text.splitlines(keepends=True)
        last = parts[-1] if parts else ""
        # an unfinished last line, or one ending in CR (maybe half a CRLF), waits for the next chunk
        carry = (
            parts.pop() if last and (last.endswith("\r") or last.splitlines()[0] == last) else ""
        )
        if len(carry) > MAX_LINE:
            raise _bad(name, f"a line is longer than {MAX_LINE} characters; this is not a scan")
        for part in parts:
            yield part.splitlines()[0]


def _decoded_lines(
    fh: IO[bytes], name: str, fmt: str, head: bytes, start: int = 0, strict_utf8: bool = False
) -> Any:
    if b"\x00" in head:
        raise _bad(name, f"{fmt.upper()} files are text, but this content is binary")
    encoding = _encoding(fh)
    if strict_utf8 and encoding != "utf-8":
        raise _bad(name, f"{fmt.upper()} text is not valid UTF-8")
    return _text_lines(fh, name, start, encoding)


# --------------------------------------------------------------------------- PLY
#
# The PLY parser is trimesh's: it reads the header line by line (an element line names an
# element and its count, a property line a scalar or a list; a repeated element replaces the
# first one in place), then
#   - ASCII: one text line per record, every record a line of its element;
#   - binary: every record of an element with the list lengths of its *first* record, and
#     the file must have exactly the size that implies.
# The counts below follow the same rules, so they are what the parser will produce.

_PLY_SIZES = {
    "char": 1,
    "uchar": 1,
    "short": 2,
    "ushort": 2,
    "int": 4,
    "int8": 1,
    "int16": 2,
    "int32": 4,
    "int64": 8,
    "uint": 4,
    "uint8": 1,
    "uint16": 2,
    "uint32": 4,
    "uint64": 8,
    "float": 4,
    "float16": 2,
    "float32": 4,
    "float64": 8,
    "double": 8,
}
_NP_UINT = {1: "u1", 2: "u2", 4: "u4", 8: "u8"}


def _ply_header(fh: IO[bytes], name: str) -> tuple[str, dict[str, dict[str, Any]], int]:
    """(format line, elements {name: {count, props: {field: (size,) | (count size, item size)}}},
    byte offset of the data)."""
    fh.seek(0)
    if b"ply" not in fh.readline(1024).lower():
        raise _bad(name, "not a PLY file: PLY files start with the magic line 'ply'")
    encoding = fh.readline(1024).decode("utf-8", "replace").strip().lower()
    elements: dict[str, dict[str, Any]] = {}
    current: str | None = None
    while True:
        if fh.tell() > MAX_HEADER:
            raise _bad(name, f"PLY header has no 'end_header' line within {MAX_HEADER} bytes")
        raw = fh.readline(MAX_HEADER)
        if not raw:
            raise _bad(name, "PLY header is truncated: no 'end_header' line")
        words = raw.decode("utf-8", "replace").strip().split()
        if "end_header" in words:
            break
        if not words:
            raise _bad(name, "PLY header has an empty line")
        if "element" in words[0]:
            if len(words) != 3:
                raise _bad(name, f"PLY element line {' '.join(words)[:60]!r} is malformed")
            try:
                count = int(words[2])
            except ValueError:
                raise _bad(name, f"PLY element {words[1]!r} has a non-integer count") from None
            if count < 0:
                raise _bad(name, f"PLY element {words[1]!r} has a negative count")
            current = words[1]
            elements[current] = {"count": count, "props": {}}
        elif "property" in words[0]:
            if current is None:
                raise _bad(name, "PLY property before any element")
            if len(words) < 3:
                raise _bad(name, f"PLY property line {' '.join(words)[:60]!r} is malformed")
            if len(words) == 3:
                if words[1] not in _PLY_SIZES:
                    raise _bad(name, f"PLY property type {words[1]!r} is unknown")
                elements[current]["props"][words[2]] = (_PLY_SIZES[words[1]],)
            elif "list" in words[1]:
                if len(words) != 5 or words[2] not in _PLY_SIZES or words[3] not in _PLY_SIZES:
                    raise _bad(name, f"PLY list property {' '.join(words)[:60]!r} is malformed")
                elements[current]["props"][words[4]] = (_PLY_SIZES[words[2]], _PLY_SIZES[words[3]])
    return encoding, elements, fh.tell()


def _ply(
    fh: IO[bytes], head: bytes, size: int, name: str, max_faces: int
) -> tuple[int, int | None]:
    encoding, elements, start = _ply_header(fh, name)
    n_vertices = elements.get("vertex", {}).get("count")
    face = elements.get("face")
    if face is None or face["count"] == 0:
        return 0, n_vertices
    if face["count"] > max_faces:  # every face is at least one triangle
        raise too_many(name, face["count"], max_faces, at_least=True)
    key = next((k for k, p in face["props"].items() if len(p) == 2 and "vertex_ind" in k), None)
    if key is None:
        raise _bad(name, "PLY face element has no 'vertex_indices' list property")
    if "ascii" in encoding:
        return _ply_ascii_faces(fh, head, start, elements, name, max_faces), n_vertices
    return _ply_binary_faces(
        fh, start, size, elements, key, "big" in encoding, name, max_faces
    ), n_vertices


def _ply_ascii_faces(
    fh: IO[bytes],
    head: bytes,
    start: int,
    elements: dict[str, dict[str, Any]],
    name: str,
    max_faces: int,
) -> int:
    lines = _decoded_lines(fh, name, "ply", b"", start, strict_utf8=True)
    for ename, e in elements.items():
        if ename == "face":
            break
        for _ in range(e["count"]):
            if next(lines, None) is None:
                raise _bad(name, f"PLY file is truncated in its {ename!r} element")
    budget = _Budget(name, max_faces)
    for _ in range(elements["face"]["count"]):
        line = next(lines, None)
        if line is None:
            raise _bad(name, "PLY file is truncated in its face element")
        budget.add(
            max(0, len(line.split()) - 3)
        )  # k corners need k + 1 numbers: k - 2 <= numbers - 3
    return budget.n


def _ply_binary_faces(
    fh: IO[bytes],
    start: int,
    size: int,
    elements: dict[str, dict[str, Any]],
    key: str,
    big: bool,
    name: str,
    max_faces: int,
) -> int:
    endian = ">" if big else "<"
    offset = start
    corners = 0
    for ename, e in elements.items():
        record = 0
        for field, prop in e["props"].items():
            if len(prop) == 1:
                record += prop[0]
                continue
            csize, isize = prop
            fh.seek(offset + record)
            blob = fh.read(csize)
            if len(blob) < csize:
                raise _bad(name, f"PLY file is truncated in its {ename!r} element")
            k = int(np.frombuffer(blob, np.dtype(endian + _NP_UINT[csize]))[0])
            if ename == "face" and field == key:
                corners = k
            record += csize + k * isize
        offset += e["count"] * record
        if offset > size:
            raise _bad(
                name,
                f"PLY file is truncated: its {ename!r} element needs more bytes than the file has",
            )
    if offset != size:
        raise _bad(name, f"PLY file has {size} bytes, its header and first records imply {offset}")
    total = elements["face"]["count"] * max(0, corners - 2)
    if total > max_faces:
        raise too_many(name, total, max_faces)
    return total


# --------------------------------------------------------------------------- OBJ, OFF


def _obj(
    fh: IO[bytes], head: bytes, size: int, name: str, max_faces: int
) -> tuple[int, int | None]:
    budget = _Budget(name, max_faces)
    n_vertices = 0
    for line in _decoded_lines(fh, name, "obj", head):
        kind = line[:2]
        if kind in ("v ", "v\t"):
            n_vertices += 1
        elif kind in ("f ", "f\t"):
            body = _SLASHES.sub("", line[2:].split("#", 1)[0])
            budget.add(max(0, len(body.split()) - 2))  # "f a b c d" -> 2 triangles
    return budget.n, n_vertices


_SLASHES = re.compile(r"/\S*")


def _off(
    fh: IO[bytes], head: bytes, size: int, name: str, max_faces: int
) -> tuple[int, int | None]:
    def tokens() -> Any:
        for line in _decoded_lines(fh, name, "off", head):
            body = line.split("#", 1)[0].strip()
            if body:
                yield body.split()

    lines = tokens()
    first = next(lines, None)
    if first is None or not re.match(r"^(ST)?C?N?4?OFF\b", " ".join(first)):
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


def _glb(
    fh: IO[bytes], head: bytes, size: int, name: str, max_faces: int
) -> tuple[int, int | None]:
    if len(head) < 20 or head[:4] != b"glTF":
        raise _bad(name, "not a GLB file: GLB files start with the magic bytes 'glTF'")
    _magic, _version, length = struct.unpack_from("<4sII", head, 0)
    if length > size:
        raise _bad(
            name, f"GLB file is truncated: its header declares {length} bytes, the file has {size}"
        )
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
                attributes = prim.get("attributes", {})
                pos = (
                    gltf_index(attributes["POSITION"], accessors, "POSITION accessor")
                    if "POSITION" in attributes
                    else None
                )
                if pos is not None:
                    n_vert += int(pos["count"])
                acc = (
                    gltf_index(prim["indices"], accessors, "indices accessor")
                    if "indices" in prim
                    else pos
                )
                if acc is None:
                    continue
                count = int(acc["count"])
                if count < 0:
                    raise ValueError("negative count")
                view = (
                    gltf_index(acc["bufferView"], views, "buffer view")
                    if "bufferView" in acc
                    else None
                )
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


# --------------------------------------------------------------------------- VTP

_PIECE = re.compile(rb"<Piece\b([^>]*)>")
_ATTR = re.compile(rb"\b(NumberOfPoints|NumberOfPolys|NumberOfStrips)\s*=\s*[\"'](\d+)[\"']")


def _vtp(
    fh: IO[bytes], head: bytes, size: int, name: str, max_faces: int
) -> tuple[int, int | None]:
    """Counts from the ``<Piece NumberOfPoints=... NumberOfPolys=...>`` tags of the XML header.

    Polygons of more than three corners make more triangles than ``NumberOfPolys``;
    the worker's full parse applies ``max_faces`` to what it really reads.
    """
    if not re.search(rb"<VTKFile\b[^>]*\btype\s*=\s*[\"']PolyData[\"']", head):
        raise _bad(name, 'not a VTK XML PolyData file: no <VTKFile type="PolyData"> in its header')
    pieces = _PIECE.findall(head)
    if not pieces:
        raise _bad(name, "VTP header has no <Piece> element in its first 64 KiB")
    n_tri, n_vert = 0, 0
    for attrs in pieces:
        vals = {k.decode(): int(v) for k, v in _ATTR.findall(attrs)}
        n_vert += vals.get("NumberOfPoints", 0)
        n_tri += vals.get("NumberOfPolys", 0) + vals.get("NumberOfStrips", 0)
        if n_tri > max_faces:
            raise too_many(name, n_tri, max_faces, at_least=True)
    return n_tri, n_vert
