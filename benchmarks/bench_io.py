"""Timing of load_mesh + validate_scan + repair_topology (not a test).

Usage::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_io.py [--scan 087_U] [--repeat 5]

Times a real 16k-face scan (binary PLY as released) and a ~256k-face surface
made by subdividing it twice (trimesh.remesh.subdivide), written as binary STL
and binary PLY to a temporary folder, plus the 200k-face synthetic lower jaw
(``make_jaw("lower", n_faces=200000, seed=1)``).  Prints the minimum and the
median of ``--repeat`` runs, in process CPU time (``--wall`` for wall-clock):
the machine is shared, so minima of CPU time are the stable numbers.
``shared ms`` is validate + repair with one :func:`repair_edges` passed to both.

Before / after numbers of the speed-up are in ``benchmarks/results/io.md``.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh

from toothseg.eval.synthetic import make_jaw
from toothseg.geometry.repair import repair_edges, repair_topology
from toothseg.geometry.validate import validate_scan
from toothseg.io.mesh_io import load_mesh
from toothseg.types import Mesh

DATA = (
    Path(os.environ.get("TOOTHSEG_SHARED", Path(__file__).resolve().parents[2] / "shared"))
    / "data"
    / "iosseg-train"
)


CLOCK = time.process_time


def _ms(fn, repeat: int) -> str:
    """'min/median' in ms over ``repeat`` runs."""
    times = []
    for _ in range(repeat):
        t = CLOCK()
        fn()
        times.append(CLOCK() - t)
    return f"{1000.0 * min(times):.0f}/{1000.0 * float(np.median(times)):.0f}"


def _shared(mesh: Mesh) -> None:
    e = repair_edges(mesh)
    validate_scan(mesh, edges=e)
    repair_topology(mesh, edges=e)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scan", action="append", help="scan name(s), default 087_U and 088_L")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--wall", action="store_true", help="wall-clock instead of process CPU time")
    args = ap.parse_args()
    global CLOCK
    if args.wall:
        CLOCK = time.perf_counter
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
            jaw = Path(tmp) / "jaw200k.stl"
            cases = [(f"{name} ply", src), (f"{name} x16 stl", stl), (f"{name} x16 ply", ply)]
            if name == scans[0]:
                j = make_jaw("lower", n_faces=200000, seed=1).mesh
                jaw.write_bytes(
                    trimesh.exchange.stl.export_stl(
                        trimesh.Trimesh(j.vertices, j.faces, process=False)
                    )
                )
                cases.append(("jaw200k stl", jaw))
            for label, path in cases:
                mesh = load_mesh(path)
                repair_topology(mesh)  # warm-up
                t_load = _ms(lambda p=path: load_mesh(p), args.repeat)
                t_val = _ms(lambda m=mesh: validate_scan(m), args.repeat)
                t_rep = _ms(lambda m=mesh: repair_topology(m), args.repeat)
                t_sh = _ms(lambda m=mesh: _shared(m), args.repeat)
                steps = ",".join(f"{r.action}:{r.count}" for r in repair_topology(mesh).repairs)
                rows.append((label, mesh.n_faces, t_load, t_val, t_rep, t_sh, steps))
    clock = "wall" if args.wall else "CPU"
    print(f"min/median {clock} ms over {args.repeat} runs")
    print(
        f"{'mesh':<16}{'faces':>8}{'load':>10}{'validate':>10}{'repair':>10}{'shared':>10}  repairs"
    )
    for label, nf, a, b, c, d, steps in rows:
        print(f"{label:<16}{nf:>8}{a:>10}{b:>10}{c:>10}{d:>10}  {steps}")


if __name__ == "__main__":
    main()
