"""Timings of the geometric core: trim, curvature, parameterization, rasterisation.

Run:  OMP_NUM_THREADS=2 .venv/bin/python benchmarks/bench_geometry.py [scan-name]

Cases: a real scan from ../shared/data/iosseg-train (repair -> trim, about 16k
faces), the same scan subdivided twice (x16, about 256k faces before trim,
230k after) and a synthetic lower jaw of 200k faces
(``make_jaw("lower", n_faces=200000, seed=1)``).  Without the real data only
the synthetic cases run.  Each line is the best of a few runs, wall clock and
process (CPU) time; on a shared machine compare the CPU column.
"""

from __future__ import annotations

import functools
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from toothseg.auto.geometry_image import build_geometry_image, rasterize
from toothseg.auto.parameterize import harmonic_rectangle
from toothseg.auto.trim import trim_to_arch
from toothseg.geometry.curvature import cotangent_laplacian, mean_curvature
from toothseg.geometry.repair import repair_topology
from toothseg.types import Mesh, WorkMesh

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "iosseg-train"


def _t(fn: Callable[[], Any], reps: int = 3) -> tuple[float, float, Any]:
    best, best_cpu, out = np.inf, np.inf, None
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        best = min(best, time.perf_counter() - t0)
        best_cpu = min(best_cpu, time.process_time() - c0)
    return best, best_cpu, out


def _cases(name: str) -> list[tuple[str, WorkMesh]]:
    from toothseg.eval.synthetic import make_jaw

    out = []
    if (DATA / f"{name}.ply").exists():
        from toothseg.io.mesh_io import load_mesh

        mesh = load_mesh(DATA / f"{name}.ply")
        out.append((f"{name}", repair_topology(mesh)))
        vs, fs = trimesh.remesh.subdivide(mesh.vertices, mesh.faces)
        vs, fs = trimesh.remesh.subdivide(vs, fs)
        out.append(
            (
                f"{name} subdivided x16",
                repair_topology(Mesh(np.asarray(vs), np.asarray(fs, np.int64))),
            )
        )
    else:
        out.append(("synthetic upper 16k", repair_topology(make_jaw("upper", n_faces=16000).mesh)))
    out.append(
        ("synthetic lower 200k", repair_topology(make_jaw("lower", n_faces=200000, seed=1).mesh))
    )
    return out


def bench(work: WorkMesh, label: str) -> None:
    big = len(work.faces) > 100_000
    reps = 2 if big else 5
    print(f"--- {label}: repaired {len(work.faces)} faces")
    t, c, trimmed = _t(lambda: trim_to_arch(work), reps)
    v, f = trimmed.vertices, trimmed.faces
    print(
        f"trim_to_arch            {t:7.3f} s  cpu {c:6.3f} s  -> {len(v)} vertices, {len(f)} faces"
    )
    t, c, _ = _t(lambda: cotangent_laplacian(v, f), reps)
    print(f"cotangent assembly      {t:7.3f} s  cpu {c:6.3f} s")
    t, c, H = _t(lambda: mean_curvature(v, f), reps)
    print(f"mean curvature          {t:7.3f} s  cpu {c:6.3f} s")
    # warm-up: the pyamg import (about 0.15 s, once per process)
    harmonic_rectangle(v, f, solver="pyamg")
    for solver in ("auto", "superlu", "pyamg"):
        t, c, p = _t(functools.partial(harmonic_rectangle, v, f, solver=solver), reps)
        print(
            f"harmonic_rectangle {solver:8s}{t:6.3f} s  cpu {c:6.3f} s  solver={p.solver} "
            f"flips={p.flipped} weights={p.weights}"
        )
    p = harmonic_rectangle(v, f)
    t, c, _ = _t(lambda: rasterize(p.uv, f), reps)
    print(f"rasterize 256x1024      {t:7.3f} s  cpu {c:6.3f} s")
    t, c, _ = _t(lambda: build_geometry_image(v, f, p.uv, H), reps)
    print(f"build_geometry_image    {t:7.3f} s  cpu {c:6.3f} s")


def main() -> None:
    name = sys.argv[1] if len(sys.argv) > 1 else "007_U"
    for label, work in _cases(name):
        bench(work, label)


if __name__ == "__main__":
    main()
