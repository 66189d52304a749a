"""Regenerate the bundled example scan deterministically.

Writes ``lower_jaw.ply`` (binary PLY, vertex order exactly as generated) and
``lower_jaw.json`` (Teeth3DS labels: jaw, labels, instances, face_labels) next
to this script::

    .venv/bin/python examples/make_examples.py
"""

from __future__ import annotations

import json
from pathlib import Path

import trimesh

from toothseg.eval.synthetic import make_jaw, to_teeth3ds

HERE = Path(__file__).resolve().parent


def main(out_dir: Path = HERE) -> None:
    jaw = make_jaw("lower", n_faces=20000, missing=(35,), seed=2024, crowding=0.5, rotate=True)
    mesh = trimesh.Trimesh(jaw.mesh.vertices, jaw.mesh.faces, process=False)
    (out_dir / "lower_jaw.ply").write_bytes(mesh.export(file_type="ply", encoding="binary"))
    doc = to_teeth3ds(jaw)
    (out_dir / "lower_jaw.json").write_text(json.dumps(doc, separators=(",", ":")))
    print(
        f"wrote {out_dir}/lower_jaw.ply ({mesh.vertices.shape[0]} vertices, "
        f"{mesh.faces.shape[0]} faces) and lower_jaw.json (teeth {list(jaw.teeth)})"
    )


if __name__ == "__main__":
    main()
