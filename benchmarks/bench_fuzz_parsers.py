"""Long fuzz run of every mesh parser (the CI run is tests/io/test_fuzz_parsers.py).

For each seed of :func:`toothseg_service.testing.fuzz_seeds` (STL binary/ASCII, PLY binary/ASCII/
polygons, OBJ, OFF, GLB; with ``--real``, also examples/lower_jaw.ply exported to every
format) a mutation loop feeds ``toothseg.io.mesh_io.load_mesh`` and the upload check
``toothseg_service.sniff.inspect_upload``.  Counted:

- executions per parser;
- crashes: any exception that is not a ``ToothSegError`` (parser) or a 4xx problem (upload
  check), and any file where the upload check counts fewer triangles than the parser makes;
  unique crashes by (target, exception type, innermost frame), with a reproducer written to
  ``--crash-dir``;
- hangs: one execution over ``--hang-s`` (2 s);
- memory: the process's peak RSS (ru_maxrss), a blow-up if over 1 GiB.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_fuzz_parsers.py --executions 1000000 \\
        --jobs 2
    .venv/bin/python benchmarks/bench_fuzz_parsers.py --seconds 60          # a bounded run

Writes benchmarks/results/fuzz.md (unless --no-write).
"""

from __future__ import annotations

import argparse
import hashlib
import multiprocessing as mp
import os
import platform
import random
import re
import resource
import sys
import tempfile
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

_NUMBER = re.compile(rb"-?\d+(\.\d+)?")
_EXTREME = [
    b"0",
    b"-1",
    b"3",
    b"255",
    b"65536",
    b"2147483647",
    b"4294967295",
    b"99999999999",
    b"1e308",
    b"nan",
    b"inf",
    b"-0",
    b"1.5",
]
MAX_FACES = 2_000_000  # the service default: what a real deployment parses


def seeds(real: bool) -> dict[str, bytes]:
    from toothseg_service.testing import fuzz_seeds

    out = fuzz_seeds()
    if real:
        import trimesh

        m = trimesh.load(ROOT / "examples" / "lower_jaw.ply", process=False)
        out["ply-real"] = (ROOT / "examples" / "lower_jaw.ply").read_bytes()
        for fmt, ft in (("stl", "stl"), ("obj", "obj"), ("off", "off"), ("glb", "glb")):
            d = m.export(file_type=ft)
            out[f"{fmt}-real"] = d if isinstance(d, bytes) else str(d).encode()
    return out


def mutate(rng: random.Random, seed: bytes, corpus: list[bytes]) -> bytes:
    data = bytearray(seed)
    for _ in range(rng.randint(1, 6)):
        n = len(data)
        if n == 0:
            break
        i = rng.randrange(n)
        op = rng.random()
        if op < 0.25:
            for _ in range(rng.randint(1, 8)):
                data[rng.randrange(n)] = rng.randrange(256)
        elif op < 0.35:
            del data[i:]
        elif op < 0.5:
            data[i:i] = os.urandom(rng.randint(1, 32))
        elif op < 0.6:
            del data[i : i + rng.randint(1, 512)]
        elif op < 0.7:
            data[i:i] = data[i : min(n, i + rng.randint(1, 4096))]
        elif op < 0.8:  # splice another corpus entry of the same format
            other = rng.choice(corpus)
            j = rng.randrange(len(other)) if other else 0
            data[i:] = other[j:]
        else:
            spans = [m.span() for m in _NUMBER.finditer(bytes(data[: 1 << 14]))]
            if spans:
                a, b = rng.choice(spans)
                data[a:b] = rng.choice(_EXTREME)
            elif n >= 4:  # binary: overwrite a 32-bit field with an extreme value
                j = rng.randrange(max(1, n - 4))
                data[j : j + 4] = rng.choice(
                    [
                        b"\xff\xff\xff\xff",
                        b"\x00\x00\x00\x80",
                        b"\x00\x00\x00\x00",
                        b"\xff\xff\xff\x7f",
                    ]
                )
    return bytes(data)


def _signature(target: str, exc: BaseException) -> str:
    tb = traceback.extract_tb(exc.__traceback__)
    frame = tb[-1] if tb else None
    where = f"{Path(frame.filename).name}:{frame.lineno}" if frame else "?"
    return f"{target}: {type(exc).__name__} at {where}"


def fuzz_one(args: tuple[str, bytes, list[bytes], int, float, float, int, str]) -> dict:
    name, seed, corpus, executions, seconds, hang_s, rng_seed, crash_dir = args
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import warnings

    warnings.simplefilter("ignore")
    from toothseg.errors import ToothSegError
    from toothseg.io.mesh_io import load_mesh
    from toothseg_jobs.problems import ProblemError
    from toothseg_service.sniff import inspect_upload

    fmt = name.split("-")[0]
    rng = random.Random(rng_seed)
    crashes: dict[str, int] = {}
    hangs, n, slowest = 0, 0, 0.0
    t_end = time.monotonic() + seconds if seconds > 0 else float("inf")
    tmp = Path(
        tempfile.mkdtemp(
            prefix=f"fuzz-{name}-", dir="/dev/shm" if Path("/dev/shm").is_dir() else None
        )
    )
    path = tmp / f"upload.{fmt}"
    try:  # warm up (lazy imports inside the parsers) so the first execution is timed like the rest
        load_mesh(seed, file_type=fmt, max_faces=MAX_FACES)
    except ToothSegError:
        pass

    def crash(sig: str, data: bytes) -> None:
        if sig not in crashes:
            Path(crash_dir).mkdir(parents=True, exist_ok=True)
            h = hashlib.sha256(data).hexdigest()[:12]
            (Path(crash_dir) / f"{name}-{h}.{fmt}").write_bytes(data)
            (Path(crash_dir) / f"{name}-{h}.txt").write_text(sig + "\n")
        crashes[sig] = crashes.get(sig, 0) + 1

    while n < executions and time.monotonic() < t_end:
        data = mutate(rng, seed, corpus) if n else seed
        t0 = time.perf_counter()
        mesh = summary = None
        try:
            mesh = load_mesh(data, file_type=fmt, max_faces=MAX_FACES)
        except ToothSegError:
            pass
        except Exception as exc:  # noqa: BLE001 - a crash is what we look for
            crash(_signature("load_mesh", exc), data)
        path.write_bytes(data)
        try:
            summary = inspect_upload(path, fmt, "fuzz", MAX_FACES)
        except ProblemError as exc:
            if not 400 <= exc.status < 500:
                crash(f"inspect_upload: status {exc.status}", data)
        except Exception as exc:  # noqa: BLE001
            crash(_signature("inspect_upload", exc), data)
        if mesh is not None and summary is not None and summary["n_faces"] < mesh.n_faces:
            crash("inspect_upload: counts fewer triangles than load_mesh makes", data)
        dt = time.perf_counter() - t0
        slowest = max(slowest, dt)
        if dt > hang_s:
            hangs += 1
            crash(f"hang over {hang_s:g} s", data)
        n += 1
    path.unlink(missing_ok=True)
    tmp.rmdir()
    return {
        "name": name,
        "executions": n,
        "crashes": crashes,
        "hangs": hangs,
        "slowest_s": slowest,
        "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--executions", type=int, default=1_000_000, help="per seed")
    p.add_argument("--seconds", type=float, default=0.0, help="per seed; 0 = until --executions")
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--hang-s", type=float, default=2.0)
    p.add_argument(
        "--real", action="store_true", help="also seed with examples/lower_jaw.ply in every format"
    )
    p.add_argument("--only", default="", help="comma separated seed names")
    p.add_argument("--crash-dir", default=str(ROOT / "benchmarks" / "results" / "fuzz-crashes"))
    p.add_argument("--no-write", action="store_true")
    a = p.parse_args(argv)
    corpus = seeds(a.real)
    names = [n for n in corpus if not a.only or n in a.only.split(",")]
    by_fmt: dict[str, list[bytes]] = {}
    for n in corpus:
        by_fmt.setdefault(n.split("-")[0], []).append(corpus[n])
    jobs = [
        (n, corpus[n], by_fmt[n.split("-")[0]], a.executions, a.seconds, a.hang_s, i, a.crash_dir)
        for i, n in enumerate(names)
    ]
    t0 = time.monotonic()
    ctx = mp.get_context("spawn")
    with ctx.Pool(a.jobs, maxtasksperchild=1) as pool:
        results = pool.map(fuzz_one, jobs, chunksize=1)
    wall = time.monotonic() - t0
    command_args = argv if argv is not None else sys.argv[1:]
    lines = [
        "# Mesh parser fuzzing (benchmarks/bench_fuzz_parsers.py)",
        "",
        f"- machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs (shared), "
        f"Python {platform.python_version()}",
        f"- command: `{' '.join(['benchmarks/bench_fuzz_parsers.py', *command_args])}`",
        f"- wall time {wall:.0f} s; targets per execution: `load_mesh` (max_faces={MAX_FACES}) and "
        "`toothseg_service.sniff.inspect_upload`; a crash is a non-ToothSegError "
        "exception, a non-4xx upload problem, or an upload count below the parser's triangles",
        "",
        f"| seed | executions | exec/s | unique crashes | hangs > {a.hang_s:g}s | "
        "slowest exec s | peak RSS MB |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in results:
        per = a.seconds if a.seconds > 0 else wall
        lines.append(
            f"| {r['name']} | {r['executions']} | {r['executions'] / max(per, 1e-9):.0f} | "
            f"{len(r['crashes'])} | {r['hangs']} | {r['slowest_s']:.3f} | {r['max_rss_mb']:.0f} |"
        )
    crashes = {k: v for r in results for k, v in r["crashes"].items()}
    lines += [
        "",
        f"Total executions: {sum(r['executions'] for r in results)}; unique crashes: "
        f"{len(crashes)}.",
    ]
    for sig, count in sorted(crashes.items()):
        lines.append(f"- `{sig}` ({count}x); reproducers in `{a.crash_dir}`")
    text = "\n".join(lines) + "\n"
    print(text)
    if not a.no_write:
        (ROOT / "benchmarks" / "results" / "fuzz.md").write_text(text)
    return 1 if crashes else 0


if __name__ == "__main__":
    raise SystemExit(main())
