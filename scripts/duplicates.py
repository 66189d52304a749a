"""Find mesh primitives written outside ``toothseg/geometry/topology.py``.

The primitives -- undirected edge keys, half-edge tables, face cross products (areas,
normals), and functions or classes named after them -- are computed in one module; this
script lists every other place that writes one out, except the named exceptions below.

    python scripts/duplicates.py            # exit 1 and one line per finding when any

``tests/test_duplicates.py`` runs it.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HOME = "toothseg/geometry/topology.py"

PATTERNS = {
    "face cross product (area / normal)": re.compile(
        r"np\.cross\(\s*\w+\[\s*(?:\w+\s*\[)?\s*:\s*,\s*1\s*\]\]?\s*-\s*\w+\[\s*(?:\w+\s*\[)?\s*:\s*,\s*0\s*\]"
    ),
    "undirected edge key": re.compile(
        r"np\.minimum\(\s*\w+\s*,\s*\w+\s*\)(?:\.astype\([^)]*\))?\s*\*"
    ),
    "half-edge table": re.compile(
        r"\b(?:f|faces)\[\s*:\s*,\s*\[\s*1\s*,\s*2\s*,\s*0\s*\]\s*\]\s*(?:\.T)?\s*\.(?:ravel|reshape)"
        r"|\[\s*:\s*,\s*\[\s*0\s*,\s*1\s*,\s*1\s*,\s*2"
    ),
    "primitive defined again": re.compile(
        r"^\s*(?:def|class)\s+_?(?:face_areas|face_normals|vertex_normals|edge_topology|mesh_edges|dual_graph"
        r"|face_adjacency|EdgeTopology|DualGraph)\b"
    ),
}

#: (file, pattern) -> why it stays
EXCEPTIONS = {
    ("toothseg/geometry/repair.py", "half-edge table"): "RepairEdges: corner-major half-edges that "
    "repair filters after each removal without sorting again (RepairEdges.subset)",
    ("toothseg/export.py", "primitive defined again"): "export.vertex_normals: the float32 unit "
    "normals glTF needs, built on topology.vertex_normal_sums",
    ("toothseg/geometry/curvature.py", "face cross product (area / normal)"): "the cotangent "
    "Laplacian's corner cotangents and normals in one component-major pass",
}


def findings(root: Path = ROOT) -> list[str]:
    """``file:line: kind: code`` for every primitive written outside the topology module."""
    out = []
    for path in sorted((root / "toothseg").rglob("*.py")):
        rel = path.relative_to(root).as_posix()
        if rel == HOME:
            continue
        for no, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            for name, pat in PATTERNS.items():
                if pat.search(line) and (rel, name) not in EXCEPTIONS:
                    out.append(f"{rel}:{no}: {name}: {line.strip()}")
    return out


def main() -> int:
    found = findings(Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT)
    for line in found:
        print(line)
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
