"""Timing of load_mesh + validate_scan + repair_topology (not a test).

Usage::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_io.py [--scan 087_U] [--repeat 5]

Times a real 16k-face scan (binary PLY as released) and a ~256k-face surface
made by subdividing it twice (trimesh.remesh.subdivide), written as binary STL
and binary PLY to a temporary folder.  Prints the median of ``--repeat`` runs.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh

from toothseg.mesh_io import load_mesh
from toothseg.repair import repair_topology, validate_scan

DATA = Path(os.environ.get("TOOTHSEG_SHARED", Path(__file__).resolve().parents[2] / "shared")) / "data" / "iosseg-train"


def _median_ms(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1000.0 * float(np.median(times))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scan", action="append", help="scan name(s), default 087_U and 088_L")
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    scans = args.scan or ["087_U", "088_L"]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in scans:
            src = DATA / f"{name}.ply"
            base = load_mesh(src)
            v, f = base.vertices, base.faces
            for _ in range(2):
                v, f = trimesh.remesh.subdivide(v, f)
            big = trimesh.Trimesh(v, f, process=False)
            stl = Path(tmp) / f"{name}_big.stl"
            ply = Path(tmp) / f"{name}_big.ply"
            stl.write_bytes(trimesh.exchange.stl.export_stl(big))
            ply.write_bytes(trimesh.exchange.ply.export_ply(big, encoding="binary"))
            for label, path in [(f"{name} ply", src), (f"{name} x16 stl", stl), (f"{name} x16 ply", ply)]:
                mesh = load_mesh(path)
                repair_topology(mesh)  # warm-up
                t_load = _median_ms(lambda p=path: load_mesh(p), args.repeat)
                t_val = _median_ms(lambda m=mesh: validate_scan(m), args.repeat)
                t_rep = _median_ms(lambda m=mesh: repair_topology(m), args.repeat)
                steps = ",".join(f"{r.action}:{r.count}" for r in repair_topology(mesh).repairs)
                rows.append((label, mesh.n_faces, t_load, t_val, t_rep, steps))
    print(f"{'mesh':<18}{'faces':>8}{'load ms':>10}{'validate ms':>13}{'repair ms':>11}  repairs")
    for label, nf, a, b, c, steps in rows:
        print(f"{label:<18}{nf:>8}{a:>10.1f}{b:>13.1f}{c:>11.1f}  {steps}")


if __name__ == "__main__":
    main()
