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

import re
from pathlib import Path

from toothseg.errors import (
    MeshFormatError,
    MeshTooLargeError,
    ToothSegError,
    UnsupportedFormatError,
)
from toothseg.io._common import (
    SUPPORTED_FORMATS,
    _normalise_type,
    _one_line,
)
from toothseg.io.glb import _load_glb
from toothseg.io.obj import _load_obj
from toothseg.io.off import _load_off
from toothseg.io.ply import _load_ply
from toothseg.io.stl import _binary_stl_size_ok, _load_stl, _looks_ascii_stl, row_hash
from toothseg.io.vtp import _load_vtp, _looks_vtp
from toothseg.types import Mesh

__all__ = ["SUPPORTED_FORMATS", "load_mesh", "row_hash", "sniff_format"]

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


_LOADERS = {
    "stl": _load_stl,
    "ply": _load_ply,
    "obj": _load_obj,
    "off": _load_off,
    "glb": _load_glb,
    "vtp": _load_vtp,
}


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
            raise MeshFormatError(
                f"cannot read {name!r}: {exc.strerror or _one_line(exc)}"
            ) from None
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
