"""VTK XML PolyData (VTP), with the standard library's XML parser: polygons, then triangle
strips, become the faces.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from typing import Any

import numpy as np

from toothseg.errors import (
    InvalidMeshError,
    MeshFormatError,
    MeshTooLargeError,
    UnsupportedFormatError,
)
from toothseg.io._common import (
    _AS_IN_FILE,
    _check_face_budget,
    _fan_triangulate,
    _finalize,
    _one_line,
)
from toothseg.types import Mesh

_VTK_DTYPES = {
    "Int8": "i1",
    "UInt8": "u1",
    "Int16": "i2",
    "UInt16": "u2",
    "Int32": "i4",
    "UInt32": "u4",
    "Int64": "i8",
    "UInt64": "u8",
    "Float32": "f4",
    "Float64": "f8",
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
    max_bytes : int
        Largest decoded size of one array: a header that declares more, or a compressed
        block that inflates past its declared size (a decompression bomb), is refused
        before the memory is spent.
    """

    def __init__(
        self, root: object, appended: bytes, appended_encoding: str, max_bytes: int
    ) -> None:
        self.max_bytes = max_bytes
        attrib = root.attrib  # type: ignore[attr-defined]
        self.order = ">" if attrib.get("byte_order", "LittleEndian") == "BigEndian" else "<"
        header = attrib.get("header_type", "UInt32")
        if header not in ("UInt32", "UInt64"):
            raise MeshFormatError(f"VTP header_type {header!r} is not UInt32 or UInt64")
        self.header = np.dtype(self.order + _VTK_DTYPES[header])
        comp = attrib.get("compressor", "")
        self.decompress: Callable[[bytes, int], bytes] | None
        if comp in ("", "vtkZLibDataCompressor"):
            self.decompress = _inflate_zlib if comp else None
        elif comp == "vtkLZMADataCompressor":
            self.decompress = _inflate_lzma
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
                self._check_size(nbytes)
                if used:
                    payload = self._b64(text_or_raw[used : used + 4 * -(-nbytes // 3)])
                else:
                    payload = self._b64(text_or_raw[: 4 * -(-(hs + nbytes) // 3)])[hs:]
            else:
                if len(text_or_raw) < hs:
                    raise MeshFormatError("VTP array is truncated (header)")
                nbytes = int(np.frombuffer(text_or_raw[:hs], self.header)[0])
                self._check_size(nbytes)
                payload = text_or_raw[hs : hs + nbytes]
            if len(payload) < nbytes:
                raise MeshFormatError(
                    f"VTP array is truncated: {nbytes} bytes declared, {len(payload)} read"
                )
            return payload[:nbytes]
        # compressed
        if encoded:
            (nblocks,), _ = self._header_from_b64(text_or_raw, 1)
            self._check_blocks(int(nblocks))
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
            self._check_blocks(nblocks)
            hbytes = (3 + nblocks) * hs
            words = np.frombuffer(text_or_raw[:hbytes], self.header)
            if words.size < 3 + nblocks:
                raise MeshFormatError("VTP array is truncated (header)")
            csizes = words[3:].astype(np.int64)
            total = int(csizes.sum())
            blob = text_or_raw[hbytes : hbytes + total]
        if len(blob) < total:
            raise MeshFormatError("VTP array is truncated (compressed data)")
        block, last = int(words[1]), int(words[2])
        sizes = [block] * len(csizes)
        if sizes and last:
            sizes[-1] = last
        self._check_size(sum(sizes))
        out, pos = [], 0
        for size, expect in zip(csizes.tolist(), sizes, strict=True):
            out.append(self.decompress(blob[pos : pos + size], expect))
            pos += size
        return b"".join(out)

    def _check_size(self, nbytes: int) -> None:
        if nbytes < 0 or nbytes > self.max_bytes:
            raise MeshTooLargeError(
                f"VTP array declares {nbytes} bytes, more than the {self.max_bytes} a mesh "
                "within the face limit needs"
            )

    def _check_blocks(self, nblocks: int) -> None:
        if nblocks < 0 or nblocks > self.max_bytes // 16 + 1:
            raise MeshFormatError(f"VTP compressed array declares {nblocks} blocks")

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


def _inflate(decompressor: Any, data: bytes, expect: int) -> bytes:
    """Decompress one block, reading at most one byte past its declared size."""
    out: bytes = decompressor.decompress(data, expect + 1)
    if len(out) > expect:
        raise MeshFormatError(
            f"VTP compressed block inflates past its declared {expect} bytes "
            "(a decompression bomb?)"
        )
    return out


def _inflate_zlib(data: bytes, expect: int) -> bytes:
    import zlib

    try:
        return _inflate(zlib.decompressobj(), data, expect)
    except zlib.error as exc:
        raise MeshFormatError(f"VTP zlib block is corrupt: {_one_line(exc)}") from None


def _inflate_lzma(data: bytes, expect: int) -> bytes:
    import lzma

    try:
        return _inflate(lzma.LZMADecompressor(), data, expect)
    except lzma.LZMAError as exc:
        raise MeshFormatError(f"VTP LZMA block is corrupt: {_one_line(exc)}") from None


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


def _vtp_cells(
    arrays: _VtpArrays, el: object, n_cells: int, what: str
) -> tuple[np.ndarray, np.ndarray]:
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
        raise MeshFormatError(f"VTP {what}: {n_cells} cells declared, {off.size} offsets read")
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

    _check_face_budget(
        sum(count(p, "NumberOfPolys") + count(p, "NumberOfStrips") for p in pieces), max_faces
    )
    # the largest array a mesh within the limit needs: points and corner indices are each
    # at most 3 per triangle, 3 float64 components per point
    arrays = _VtpArrays(root, appended, encoding, max_bytes=72 * max_faces + (1 << 20))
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
