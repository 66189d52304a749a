"""No mesh primitive (edge keys, half-edge tables, face areas / normals) is written outside
``toothseg/geometry/topology.py``, except the exceptions named in scripts/duplicates.py."""

from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("duplicates", ROOT / "scripts" / "duplicates.py")
assert _spec is not None and _spec.loader is not None
duplicates = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(duplicates)


def test_no_repeated_mesh_primitives():
    assert duplicates.findings() == []


def test_the_finder_sees_a_planted_copy(tmp_path: Path):
    pkg = tmp_path / "toothseg" / "auto"
    pkg.mkdir(parents=True)
    (pkg / "copy.py").write_text(
        "def f(v, f):\n"
        "    tri = v[f]\n"
        "    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - "
        "tri[:, 0]), axis=1)\n    key = np.minimum(a, b) * n + np.maximum(a, b)\n",
        encoding="utf-8",
    )
    found = duplicates.findings(tmp_path)
    assert [line.split(": ")[1] for line in found] == [
        "face cross product (area / normal)",
        "undirected edge key",
    ]
