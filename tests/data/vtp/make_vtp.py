"""Write the VTP fixtures of tests/io/test_mesh_io_vtp.py with VTK's own XML writer.

Not run by the tests (they read the committed files, so CI needs no VTK); rerun by hand
after changing the fixtures::

    python -m venv /tmp/vtkenv && /tmp/vtkenv/bin/pip install vtk numpy
    /tmp/vtkenv/bin/python tests/data/vtp/make_vtp.py

Each ``NAME.vtp`` comes with the writer settings in ``expected.json`` together with the
points and triangles the reader must return (file order; polygons fan-triangulated in
place, then the strips, VTK's cell order) and the per-cell ``Label`` array.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import vtk
from vtk.util.numpy_support import numpy_to_vtk

HERE = Path(__file__).resolve().parent

# an unreferenced point (4), a degenerate triangle (0, 0, 1) and a duplicate one
V = np.array(
    [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.5], [9, 9, 9], [2, 0.5, 1], [0.25, 0.125, 3]],
    dtype=np.float64,
)
TRIS = [[3, 1, 2], [0, 1, 2], [1, 3, 5], [0, 0, 1], [3, 1, 2], [6, 0, 5]]


def _cells(cells: list[list[int]]) -> vtk.vtkCellArray:
    arr = vtk.vtkCellArray()
    for c in cells:
        arr.InsertNextCell(len(c))
        for i in c:
            arr.InsertCellPoint(i)
    return arr


def polydata(points: np.ndarray, polys, strips=(), verts=(), float64=False) -> vtk.vtkPolyData:
    pd = vtk.vtkPolyData()
    pts = vtk.vtkPoints()
    pts.SetDataTypeToDouble() if float64 else pts.SetDataTypeToFloat()
    for p in points:
        pts.InsertNextPoint(*p)
    pd.SetPoints(pts)
    pd.SetPolys(_cells(list(polys)))
    if strips:
        pd.SetStrips(_cells(list(strips)))
    if verts:
        pd.SetVerts(_cells(list(verts)))
    n_cells = pd.GetNumberOfCells()
    label = numpy_to_vtk(np.arange(n_cells, dtype=np.int32) * 10, deep=True)
    label.SetName("Label")
    pd.GetCellData().AddArray(label)
    return pd


def write(
    pd: vtk.vtkPolyData,
    name: str,
    mode: str,
    compressor: str | None,
    header64: bool,
    encode: bool = False,
    big_endian: bool = False,
) -> dict:
    w = vtk.vtkXMLPolyDataWriter()
    w.SetFileName(str(HERE / f"{name}.vtp"))
    w.SetInputData(pd)
    {
        "ascii": w.SetDataModeToAscii,
        "binary": w.SetDataModeToBinary,
        "appended": w.SetDataModeToAppended,
    }[mode]()
    w.SetEncodeAppendedData(1 if encode else 0)
    w.SetHeaderTypeToUInt64() if header64 else w.SetHeaderTypeToUInt32()
    w.SetByteOrderToBigEndian() if big_endian else w.SetByteOrderToLittleEndian()
    if compressor is None:
        w.SetCompressorTypeToNone()
    elif compressor == "zlib":
        w.SetCompressorTypeToZLib()
    elif compressor == "lzma":
        w.SetCompressorTypeToLZMA()
    assert w.Write() == 1
    return {
        "mode": mode,
        "compressor": compressor,
        "header": "UInt64" if header64 else "UInt32",
        "base64_appended": encode,
        "big_endian": big_endian,
    }


def fan(cells: list[list[int]]) -> list[list[int]]:
    return [[c[0], c[i], c[i + 1]] for c in cells for i in range(1, len(c) - 1)]


def vtk_strip_triangles(points: np.ndarray, strips: list[list[int]]) -> list[list[int]]:
    """The strips' triangles as VTK itself splits them (vtkTriangleFilter)."""
    pd = vtk.vtkPolyData()
    pts = vtk.vtkPoints()
    for p in points:
        pts.InsertNextPoint(*p)
    pd.SetPoints(pts)
    pd.SetStrips(_cells(strips))
    tf = vtk.vtkTriangleFilter()
    tf.SetInputData(pd)
    tf.Update()
    out = tf.GetOutput()
    return [[out.GetCell(i).GetPointId(k) for k in range(3)] for i in range(out.GetNumberOfCells())]


def main() -> None:
    expected: dict[str, dict] = {}
    plain = polydata(V, TRIS)
    tri = {"vertices": V.tolist(), "faces": TRIS, "labels": [10 * i for i in range(len(TRIS))]}
    for name, kw in {
        "ascii": dict(mode="ascii", compressor=None, header64=False),
        "binary_raw32": dict(mode="binary", compressor=None, header64=False),
        "binary_zlib64": dict(mode="binary", compressor="zlib", header64=True),
        "appended_raw_zlib64": dict(mode="appended", compressor="zlib", header64=True),
        "appended_raw_none32": dict(mode="appended", compressor=None, header64=False),
        "appended_b64_none32": dict(mode="appended", compressor=None, header64=False, encode=True),
        "appended_b64_zlib32": dict(
            mode="appended", compressor="zlib", header64=False, encode=True
        ),
        "appended_raw_lzma64_big": dict(
            mode="appended", compressor="lzma", header64=True, big_endian=True
        ),
    }.items():
        expected[name] = {**write(plain, name, **kw), **tri}
    # VTK's default writer settings (what vedo / Mesh_Labeler produce), double points
    w = vtk.vtkXMLPolyDataWriter()
    w.SetFileName(str(HERE / "default_writer.vtp"))
    w.SetInputData(polydata(V, TRIS, float64=True))
    assert w.Write() == 1
    expected["default_writer"] = {"mode": "default", **tri}

    # vertex cells (skipped), triangles and a quad (fan-triangulated), a strip
    polys = [[0, 1, 3, 2], [1, 5, 3], [6, 0, 5]]
    strips = [[0, 1, 2, 3, 5]]
    verts = [[4]]
    strip_tris = vtk_strip_triangles(V, strips)
    mixed = polydata(V, polys, strips=strips, verts=verts)
    expected["mixed_cells"] = {
        **write(mixed, "mixed_cells", mode="appended", compressor="zlib", header64=True),
        "vertices": V.tolist(),
        "faces": fan(polys) + strip_tris,
        # VTK numbers cells verts, lines, polys, strips: the vertex cell is label 0
        "labels": [10 * i for i in range(len(verts) + len(polys) + len(strips))],
    }
    (HERE / "expected.json").write_text(json.dumps(expected, indent=1) + "\n")
    print("VTK", vtk.vtkVersion.GetVTKVersion(), "wrote", ", ".join(sorted(expected)))


if __name__ == "__main__":
    main()
