"""Long fuzz run of every mesh parser and every CT volume reader (the CI runs are
tests/io/test_fuzz_parsers.py and tests/io/test_fuzz_volumes.py).

Parsers (the unit the 1,000,000-execution bar counts): STL binary, STL ASCII, PLY binary,
PLY ASCII, OBJ, OFF, GLB, VTP (mesh targets: ``toothseg.io.mesh_io.load_mesh`` and the
upload check ``toothseg_service.sniff.inspect_upload``) and NIfTI, NRRD, DICOM (volume
target: ``toothseg.io.volume.load_volume``).  Each parser's executions are split evenly over
its seeds:

- small synthetic seeds of :func:`toothseg_service.testing.fuzz_seeds` (a 48-triangle cap,
  quad grids) and :func:`toothseg_service.testing.volume_fuzz_seeds` (an 8x8x3 CT block in
  NIfTI, NIfTI-gz, NRRD raw and gzip, and a DICOM series as a zip and as a folder with one
  slice mutated);
- with ``--real``, a 120-face patch of the real scan examples/lower_jaw.ply in every mesh
  format, and the VTP files VTK's own writer made (tests/data/vtp, every data mode and
  compressor).  Whole real scans are kept out of the loop: one OBJ execution on the 16k scan
  takes ~90 ms, so 1M would be 25 CPU-hours.

Each execution mutates its seed (byte flips, truncation, insertions, deletions, duplicated
spans, splices of another seed of the same format, numbers replaced by extreme values).
Counted:

- crashes: any exception that is not a ``ToothSegError`` (parsers) or a 4xx problem (upload
  check), and any file where the upload check counts fewer triangles than the parser makes
  (VTP: the check counts the header's cells, a polygon of k corners makes k - 2 triangles,
  so there the property is that the worker's parse with the check's count as its limit
  refuses the file);
  unique crashes by (target, exception type, innermost frame), a reproducer in ``--crash-dir``;
- hangs: one execution over ``--hang-s`` (2 s); a timer interrupts any execution after
  ``--kill-s`` (10 s) so a true hang is counted instead of stalling the run;
- memory blow-ups: the worker's peak RSS (ru_maxrss) passing 1 GiB (the input that pushed it
  over is kept); the address space is capped at ``--rlimit-gb`` so a runaway allocation fails
  inside the worker as a counted crash instead of taking the machine.

    OMP_NUM_THREADS=1 nice -n 19 .venv/bin/python benchmarks/bench_fuzz_parsers.py --real \\
        --executions 1000000 --jobs 2            # the bar: 1M per parser (about 2 CPU-hours)
    .venv/bin/python benchmarks/bench_fuzz_parsers.py --executions 20000 --no-write   # a check

Progress is appended to ``--progress`` (JSON lines, one per finished chunk) so an interrupted
run keeps what it did; ``--resume`` skips the chunks already there.  Writes
benchmarks/results/fuzz.md (unless --no-write).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import multiprocessing as mp
import os
import platform
import random
import re
import resource
import shutil
import signal
import sys
import tempfile
import time
import traceback
from pathlib import Path
from typing import Any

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
BLOWUP_MB = 1024.0
CHUNK = 25_000  # executions per pool task (a worker process each, for its own peak RSS)

#: seed name prefix -> (parser, file suffix, kind)
PARSERS = {
    "stl-binary": ("STL binary", "stl", "mesh"),
    "stl-ascii": ("STL ASCII", "stl", "mesh"),
    "ply-binary": ("PLY binary", "ply", "mesh"),
    "ply-quad": ("PLY binary", "ply", "mesh"),
    "ply-ascii": ("PLY ASCII", "ply", "mesh"),
    "obj": ("OBJ", "obj", "mesh"),
    "off": ("OFF", "off", "mesh"),
    "glb": ("GLB", "glb", "mesh"),
    "vtp": ("VTP", "vtp", "mesh"),
    "nifti": ("NIfTI", "nii", "volume"),
    "niftigz": ("NIfTI", "nii.gz", "volume"),
    "nrrd": ("NRRD", "nrrd", "volume"),
    "dicomzip": ("DICOM", "zip", "volume"),
    "dicomdir": ("DICOM", "", "dicomdir"),
}


def parser_of(name: str) -> tuple[str, str, str]:
    """(parser, file suffix, kind) of a seed name such as ``obj-tri`` or ``ply-binary-real``."""
    for prefix in sorted(PARSERS, key=len, reverse=True):
        if name == prefix or name.startswith(prefix + "-"):
            return PARSERS[prefix]
    raise KeyError(name)


def real_mesh_seeds() -> dict[str, bytes]:
    """A 120-face connected patch of examples/lower_jaw.ply in every mesh format and encoding,
    plus the VTK writer's files in tests/data/vtp."""
    import numpy as np
    import trimesh

    from toothseg_service.testing import vtp_bytes

    m = trimesh.load(ROOT / "examples" / "lower_jaw.ply", process=False)
    centre = m.vertices[np.argmax(m.vertices[:, 2])]
    d = np.linalg.norm(m.triangles_center - centre, axis=1)
    patch = m.submesh([np.argsort(d)[:120]], append=True)
    patch = trimesh.Trimesh(patch.vertices, patch.faces, process=False)

    def text(x: Any) -> bytes:
        return x if isinstance(x, bytes) else str(x).encode()

    out = {
        "stl-binary-real": text(patch.export(file_type="stl")),
        "stl-ascii-real": text(patch.export(file_type="stl_ascii")),
        "ply-binary-real": text(trimesh.exchange.ply.export_ply(patch, encoding="binary")),
        "ply-ascii-real": text(trimesh.exchange.ply.export_ply(patch, encoding="ascii")),
        "obj-real": text(patch.export(file_type="obj")),
        "off-real": text(patch.export(file_type="off")),
        "glb-real": text(patch.export(file_type="glb")),
        "vtp-ascii-real": vtp_bytes(patch.vertices, patch.faces, binary=False),
        "vtp-binary-real": vtp_bytes(patch.vertices, patch.faces, binary=True),
    }
    for f in sorted((ROOT / "tests" / "data" / "vtp").glob("*.vtp")):
        out[f"vtp-vtk-{f.stem}"] = f.read_bytes()
    return out


def seeds(real: bool) -> dict[str, bytes]:
    from toothseg_service.testing import fuzz_seeds, volume_fuzz_seeds

    out = dict(fuzz_seeds())
    out.update(volume_fuzz_seeds())
    if real:
        out.update(real_mesh_seeds())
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
            if spans and rng.random() < 0.7:
                a, b = rng.choice(spans)
                data[a:b] = rng.choice(_EXTREME)
            elif n >= 4:  # binary: overwrite a 16- or 32-bit field with an extreme value
                j = rng.randrange(max(1, n - 4))
                data[j : j + 4] = rng.choice(
                    [
                        b"\xff\xff\xff\xff",
                        b"\x00\x00\x00\x80",
                        b"\x00\x00\x00\x00",
                        b"\xff\xff\xff\x7f",
                        b"\xff\x7f\x00\x00",
                        b"\x00\x80\x00\x00",
                    ]
                )
    return bytes(data)


def _signature(target: str, exc: BaseException) -> str:
    tb = traceback.extract_tb(exc.__traceback__)
    frame = tb[-1] if tb else None
    where = f"{Path(frame.filename).name}:{frame.lineno}" if frame else "?"
    return f"{target}: {type(exc).__name__} at {where}"


class _Killed(BaseException):
    """Raised by the interval timer inside an execution that runs past --kill-s."""


def _on_alarm(*_: object) -> None:
    raise _Killed()


def fuzz_chunk(
    args: tuple[str, bytes, list[bytes], bytes, int, float, float, int, str, float, bool],
) -> dict:
    (name, seed, corpus, extra, executions, hang_s, kill_s, rng_seed, crash_dir, rlimit_gb,
     header_only) = args  # fmt: skip
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import warnings

    warnings.simplefilter("ignore")
    logging.disable(logging.CRITICAL)  # trimesh logs every malformed file it sees
    if rlimit_gb > 0:
        lim = int(rlimit_gb * 1024**3)
        resource.setrlimit(resource.RLIMIT_AS, (lim, lim))
    from toothseg.errors import MeshTooLargeError, ToothSegError
    from toothseg.io.mesh_io import load_mesh
    from toothseg.io.volume import load_volume
    from toothseg.io.volume_header import peek_volume
    from toothseg_jobs.problems import ProblemError
    from toothseg_service.sniff import inspect_upload

    _, suffix, kind = parser_of(name)
    fmt = suffix
    rng = random.Random(rng_seed)
    crashes: dict[str, int] = {}
    hangs, blowups, n, slowest = 0, 0, 0, 0.0
    tmp = Path(
        tempfile.mkdtemp(
            prefix=f"fuzz-{name}-", dir="/dev/shm" if Path("/dev/shm").is_dir() else None
        )
    )
    if kind == "dicomdir":
        folder = tmp / "series"
        folder.mkdir()
        for fname, hexdata in json.loads(extra).items():
            (folder / fname).write_bytes(bytes.fromhex(hexdata))
        path = folder / "slice_0001.dcm"
        target_path = folder
    else:
        path = tmp / (f"upload.{suffix}" if suffix else "upload")
        target_path = path
    signal.signal(signal.SIGALRM, _on_alarm)

    def crash(sig: str, data: bytes) -> None:
        if sig not in crashes:
            Path(crash_dir).mkdir(parents=True, exist_ok=True)
            h = hashlib.sha256(data).hexdigest()[:12]
            ext = suffix or "dcm"
            (Path(crash_dir) / f"{name}-{h}.{ext}").write_bytes(data)
            (Path(crash_dir) / f"{name}-{h}.txt").write_text(sig + "\n")
        crashes[sig] = crashes.get(sig, 0) + 1

    def run_mesh(data: bytes) -> None:
        mesh = summary = None
        try:
            mesh = load_mesh(data, file_type=fmt, max_faces=MAX_FACES)
        except ToothSegError:
            pass
        except (_Killed, KeyboardInterrupt):
            raise
        except Exception as exc:  # noqa: BLE001 - a crash is what we look for
            crash(_signature("load_mesh", exc), data)
        path.write_bytes(data)
        try:
            summary = inspect_upload(path, fmt, "fuzz", MAX_FACES)
        except ProblemError as exc:
            if not 400 <= exc.status < 500:
                crash(f"inspect_upload: status {exc.status}", data)
        except (_Killed, KeyboardInterrupt):
            raise
        except Exception as exc:  # noqa: BLE001
            crash(_signature("inspect_upload", exc), data)
        if mesh is not None and summary is not None and summary["n_faces"] < mesh.n_faces:
            if fmt != "vtp":
                crash("inspect_upload: counts fewer triangles than load_mesh makes", data)
            else:  # VTP's header counts cells; the worker's parse must then refuse the excess
                try:
                    load_mesh(data, file_type=fmt, max_faces=summary["n_faces"])
                    crash("VTP: more triangles than the upload check allowed were accepted", data)
                except MeshTooLargeError:
                    pass

    def run_volume(data: bytes) -> None:
        path.write_bytes(data)
        vol = header = None
        if not header_only:
            try:
                vol = load_volume(target_path)
            except ToothSegError:
                pass
            except (_Killed, KeyboardInterrupt):
                raise
            except Exception as exc:  # noqa: BLE001
                crash(_signature("load_volume", exc), data)
        if kind == "volume":  # the API's upload check (it takes files, not folders)
            try:
                header = peek_volume(path, f"upload.{suffix}")
            except ToothSegError:
                pass
            except (_Killed, KeyboardInterrupt):
                raise
            except Exception as exc:  # noqa: BLE001
                crash(_signature("peek_volume", exc), data)
        if vol is not None and header is not None and header.n_voxels < vol.data.size:
            crash("peek_volume: declares fewer voxels than load_volume reads", data)

    run = run_mesh if kind == "mesh" else run_volume
    try:  # warm up (lazy imports inside the parsers) so the first execution is timed like the rest
        run(seed)
    except _Killed:
        pass
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    while n < executions:
        data = mutate(rng, seed, corpus)
        t0 = time.perf_counter()
        signal.setitimer(signal.ITIMER_REAL, kill_s)
        try:
            run(data)
        except _Killed:
            crash(f"killed after {kill_s:g} s", data)
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
        dt = time.perf_counter() - t0
        slowest = max(slowest, dt)
        if dt > hang_s:
            hangs += 1
            crash(f"hang over {hang_s:g} s", data)
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        if rss > BLOWUP_MB >= peak:
            blowups += 1
            crash(f"peak RSS over {BLOWUP_MB:g} MB", data)
        peak = rss
        n += 1
    shutil.rmtree(tmp, ignore_errors=True)
    return {
        "name": name,
        "parser": parser_of(name)[0] + (" upload check" if header_only else ""),
        "rng_seed": rng_seed,
        "executions": n,
        "crashes": crashes,
        "hangs": hangs,
        "blowups": blowups,
        "slowest_s": slowest,
        "max_rss_mb": peak,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--executions", type=int, default=1_000_000, help="per parser")
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--hang-s", type=float, default=2.0)
    p.add_argument("--kill-s", type=float, default=10.0)
    p.add_argument("--rlimit-gb", type=float, default=4.0)
    p.add_argument("--real", action="store_true", help="add the real-scan patch and VTK's files")
    p.add_argument("--only", default="", help="comma separated parsers (e.g. OBJ,NIfTI)")
    p.add_argument(
        "--volume-header-only",
        action="store_true",
        help="fuzz only the API's volume upload check (peek_volume) on the NIfTI, NRRD and "
        "DICOM zip seeds; reported as '<format> header'",
    )
    p.add_argument("--crash-dir", default=str(ROOT / "benchmarks" / "results" / "fuzz-crashes"))
    p.add_argument("--progress", default="/tmp/toothseg-fuzz-progress.jsonl")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--no-write", action="store_true")
    a = p.parse_args(argv)
    corpus = seeds(a.real)
    extra = corpus.pop("_dicomdir-others")
    by_parser: dict[str, list[str]] = {}
    for n in corpus:
        if a.volume_header_only and parser_of(n)[2] != "volume":
            continue
        by_parser.setdefault(parser_of(n)[0], []).append(n)
    only = {s.strip() for s in a.only.split(",") if s.strip()}
    by_fmt: dict[str, list[bytes]] = {}
    for n in corpus:
        by_fmt.setdefault(parser_of(n)[1], []).append(corpus[n])
    done: set[tuple[str, int]] = set()
    previous: list[dict] = []
    if a.resume and Path(a.progress).exists():
        previous = [json.loads(line) for line in Path(a.progress).read_text().splitlines() if line]
        done = {(r["name"], r["rng_seed"]) for r in previous}
    elif Path(a.progress).exists():
        Path(a.progress).unlink()
    jobs = []
    for parser, names in by_parser.items():
        if only and parser not in only:
            continue
        per_seed = -(-a.executions // len(names))
        for n in sorted(names):
            for c in range(-(-per_seed // CHUNK)):
                count = min(CHUNK, per_seed - c * CHUNK)
                tag = f"{n}:{c}" + (":header" if a.volume_header_only else "")
                rng_seed = int(hashlib.sha256(tag.encode()).hexdigest()[:8], 16)
                if (n, rng_seed) in done:
                    continue
                fmt = parser_of(n)[1]
                jobs.append(
                    (n, corpus[n], by_fmt[fmt], extra, count, a.hang_s, a.kill_s, rng_seed,
                     a.crash_dir, a.rlimit_gb, a.volume_header_only)
                )  # fmt: skip
    random.Random(0).shuffle(jobs)  # interleave parsers, so a cut-short run covers all of them
    t0 = time.monotonic()
    results = list(previous)
    ctx = mp.get_context("spawn")
    with ctx.Pool(a.jobs, maxtasksperchild=1) as pool, open(a.progress, "a") as log:
        for r in pool.imap_unordered(fuzz_chunk, jobs, chunksize=1):
            results.append(r)
            log.write(json.dumps(r) + "\n")
            log.flush()
    wall = time.monotonic() - t0
    rows: dict[str, dict[str, Any]] = {}
    for r in results:
        parser = r.get("parser", parser_of(r["name"])[0])
        row = rows.setdefault(
            parser, {"seeds": set(), "executions": 0, "crashes": {}, "hangs": 0, "blowups": 0,
                     "slowest_s": 0.0, "max_rss_mb": 0.0}
        )  # fmt: skip
        row["seeds"].add(r["name"])
        row["executions"] += r["executions"]
        row["hangs"] += r["hangs"]
        row["blowups"] += r["blowups"]
        row["slowest_s"] = max(row["slowest_s"], r["slowest_s"])
        row["max_rss_mb"] = max(row["max_rss_mb"], r["max_rss_mb"])
        for k, v in r["crashes"].items():
            row["crashes"][k] = row["crashes"].get(k, 0) + v
    cmd = " ".join(
        ["benchmarks/bench_fuzz_parsers.py", *(argv if argv is not None else sys.argv[1:])]
    )
    lines = [
        "# Parser fuzzing: meshes and CT volumes (benchmarks/bench_fuzz_parsers.py)",
        "",
        f"- machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs (shared), "
        f"Python {platform.python_version()}",
        f"- command: `{cmd}`",
        f"- wall time of this invocation {wall:.0f} s with {a.jobs} worker processes",
        f"- mesh targets per execution: `load_mesh` (max_faces={MAX_FACES}) and "
        "`toothseg_service.sniff.inspect_upload`; volume targets: `toothseg.io.volume.load_volume` "
        "(default voxel and unpacked-size limits) and, on files, the API's upload check "
        "`toothseg.io.volume_header.peek_volume` (rows '... upload check': that check alone)",
        "- a crash is a non-`ToothSegError` exception, a non-4xx upload problem, or an upload "
        f"count below the parser's triangles; a hang is one execution over {a.hang_s:g} s; "
        f"a blow-up is the worker's peak RSS passing {BLOWUP_MB:g} MB",
        "",
        "| parser | seeds | executions | unique crashes | hangs | memory blow-ups | slowest exec s "
        "| peak RSS MB |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for parser in sorted(rows):
        r = rows[parser]
        lines.append(
            f"| {parser} | {', '.join(sorted(r['seeds']))} | {r['executions']} | "
            f"{len(r['crashes'])} | {r['hangs']} | {r['blowups']} | {r['slowest_s']:.3f} | "
            f"{r['max_rss_mb']:.0f} |"
        )
    crashes = {k: v for r in rows.values() for k, v in r["crashes"].items()}
    lines += [
        "",
        f"Total executions: {sum(r['executions'] for r in rows.values())}; "
        f"unique crashes: {len(crashes)}.",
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
