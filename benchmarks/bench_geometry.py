"""Timings of the geometric core: curvature, parameterization, rasterisation.

Run:  OMP_NUM_THREADS=2 .venv/bin/python benchmarks/bench_geometry.py [scan-name]

Uses a real scan (repair -> trim) from ../shared/data/iosseg-train (about 16k
faces) and a 4x-subdivided copy of its trimmed disk (about 250k faces).  Falls
back to a synthetic jaw when the real data is absent.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from toothseg.curvature import cotangent_laplacian, mean_curvature
from toothseg.geometry_image import build_geometry_image, rasterize
from toothseg.parameterize import harmonic_rectangle
from toothseg.trim import trim_to_arch

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "iosseg-train"


def _t(fn: Callable[[], Any], reps: int = 3) -> tuple[float, Any]:
    best, out = np.inf, None
    for _ in range(reps):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def _load(name: str) -> tuple[np.ndarray, np.ndarray]:
    from toothseg.repair import repair_topology
    from toothseg.types import Mesh

    if (DATA / f"{name}.ply").exists():
        from toothseg.mesh_io import load_mesh

        mesh = load_mesh(DATA / f"{name}.ply")
    else:
        from toothseg.synthetic import make_jaw

        mesh = make_jaw("upper", n_faces=16000).mesh
    work = trim_to_arch(repair_topology(Mesh(mesh.vertices, mesh.faces)))
    return work.vertices, work.faces


def bench(v: np.ndarray, f: np.ndarray, label: str) -> None:
    print(f"--- {label}: {len(v)} vertices, {len(f)} faces")
    t, _ = _t(lambda: cotangent_laplacian(v, f))
    print(f"cotangent assembly      {t:7.3f} s")
    t, H = _t(lambda: mean_curvature(v, f))
    print(f"mean curvature          {t:7.3f} s")
    for solver in ("superlu", "pyamg"):
        t, p = _t(lambda s=solver: harmonic_rectangle(v, f, solver=s), reps=1 if len(f) > 100_000 else 3)
        print(f"harmonic_rectangle {solver:8s}{t:6.3f} s  solver={p.solver} flips={p.flipped} weights={p.weights}")
    t, p = _t(lambda: harmonic_rectangle(v, f), reps=1)
    print(f"harmonic_rectangle auto {t:7.3f} s  solver={p.solver}")
    t, _ = _t(lambda: rasterize(p.uv, f))
    print(f"rasterize 256x1024      {t:7.3f} s")
    t, _ = _t(lambda: build_geometry_image(v, f, p.uv, H))
    print(f"build_geometry_image    {t:7.3f} s")


def main() -> None:
    name = sys.argv[1] if len(sys.argv) > 1 else "007_U"
    v, f = _load(name)
    bench(v, f, f"{name} (repaired + trimmed)")
    vs, fs = trimesh.remesh.subdivide(v, f)
    vs, fs = trimesh.remesh.subdivide(vs, fs)
    bench(np.asarray(vs), np.asarray(fs, dtype=np.int64), f"{name} subdivided x16")


if __name__ == "__main__":
    main()
