"""Behaviour before and after the package-layout change (issue 11): the same labels, bit for bit.

Runs the public entry points -- the CLI ``toothseg segment`` (model and oracle mask) and
``toothseg partition`` (clicks simulated from the truth) -- on real scans and on a 4x
subdivided one (the proxy path), and prints a sha256 of every output's labels, with the
wall time.  Run it once in each checkout and compare the hashes:

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_layout.py --root . > after.json
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_layout.py --root ../old-checkout \\
        > before.json

``--root`` is put first on ``PYTHONPATH`` of the child processes, so the checkout's own
package is run whatever is installed.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("TOOTHSEG_SHARED", HERE.parent / "shared")) / "data" / "iosseg-train"

# the children import by the new name or, in an old checkout, the old one (written split,
# so that scripts/layout_map.py leaves it alone)
IMPORT = r"""
import importlib
def imp(new, old, name):
    try:
        return getattr(importlib.import_module(new), name)
    except ImportError:
        return getattr(importlib.import_module(old), name)
load_mesh = imp("toothseg.io.mesh_io", "toothseg" + ".mesh_io", "load_mesh")
"""

FINE = (
    IMPORT
    + r"""
import sys, json, numpy as np
make_variant = imp("toothseg.eval.variants", "toothseg" + ".variants", "make_variant")
import trimesh
m = load_mesh(sys.argv[1]); fl = np.asarray(json.load(open(sys.argv[2]))["face_labels"])
var = make_variant(m.vertices, m.faces, fl, 4 * len(m.faces), "midpoint", 10.0, seed=0)
trimesh.Trimesh(var.vertices, var.faces, process=False).export(sys.argv[3])
"""
)

CLICKS = (
    IMPORT
    + r"""
import sys, json, numpy as np
simulated_clicks = imp(
    "toothseg.eval.click_simulation", "toothseg" + ".click_simulation", "simulated_clicks"
)
m = load_mesh(sys.argv[1]); lab = np.asarray(json.load(open(sys.argv[2]))["labels"])
p = simulated_clicks(m.vertices, m.faces, lab, int(sys.argv[3]))
print(" ".join(",".join(f"{x:.6f}" for x in row) for row in p))
"""
)


def _run(root: Path, args: list[str]) -> tuple[subprocess.CompletedProcess[str], float]:
    env = {**os.environ, "PYTHONPATH": str(root)}
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, *args], cwd=root, env=env, capture_output=True, text=True
    )
    return proc, time.perf_counter() - t0


def _digest(doc: dict, keys: tuple[str, ...]) -> str:
    h = hashlib.sha256()
    for k in keys:
        h.update(json.dumps(doc.get(k), sort_keys=True).encode())
    return h.hexdigest()[:16]


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--root", type=Path, default=HERE)
    ap.add_argument("--scans", nargs="+", default=["007_U", "008_L", "013_U", "020_L"])
    ap.add_argument("--fine", default="007_L", help="scan subdivided 4x (the proxy path)")
    args = ap.parse_args()
    root = args.root.resolve()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        cases = [(n, DATA / f"{n}.ply", DATA / f"{n}.json") for n in args.scans]
        fine = Path(tmp) / f"{args.fine}_x4.ply"
        proc, _ = _run(
            root,
            [
                "-c",
                FINE,
                str(DATA / f"{args.fine}.ply"),
                str(DATA / f"{args.fine}.json"),
                str(fine),
            ],
        )
        if proc.returncode != 0:
            raise SystemExit(proc.stderr)
        cases.append((f"{args.fine}_x4", fine, None))
        for name, scan, truth in cases:
            for mode in ("model", "oracle"):
                if mode == "oracle" and truth is None:
                    continue
                out = Path(tmp) / f"{name}_{mode}.json"
                cli = ["-m", "toothseg", "segment", str(scan), "-o", str(out), "-q"]
                if mode == "oracle":
                    cli += ["--oracle", str(truth)]
                proc, wall = _run(root, cli)
                if proc.returncode != 0:
                    raise SystemExit(proc.stderr)
                doc = json.loads(out.read_text())
                rows.append(
                    {
                        "case": f"segment {name} ({mode})",
                        "sha": _digest(doc, ("labels", "instances", "jaw")),
                        "wall_s": round(wall, 2),
                    }
                )
        for name in args.scans[:2]:
            truth = json.loads((DATA / f"{name}.json").read_text())
            fdi = sorted({int(x) for x in truth["labels"]} - {0})[2]
            proc, _ = _run(
                root,
                ["-c", CLICKS, str(DATA / f"{name}.ply"), str(DATA / f"{name}.json"), str(fdi)],
            )
            if proc.returncode != 0:
                raise SystemExit(proc.stderr)
            out = Path(tmp) / f"{name}_part.json"
            proc, wall = _run(
                root,
                [
                    "-m",
                    "toothseg",
                    "partition",
                    str(DATA / f"{name}.ply"),
                    "--points",
                    *proc.stdout.split(),
                    "-o",
                    str(out),
                ],
            )
            if proc.returncode != 0:
                raise SystemExit(proc.stderr)
            doc = json.loads(out.read_text())
            rows.append(
                {
                    "case": f"partition {name} tooth {fdi}",
                    "sha": _digest(doc, ("vertices", "fdi", "level")),
                    "wall_s": round(wall, 2),
                }
            )
    json.dump(rows, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
