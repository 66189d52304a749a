"""The attack and bad-luck probes of issue 15, measured against a real `toothseg serve`.

1. 63 MB JSON body to ``POST /v1/meshes/{id}/partitions`` without a key: time to the 401 and
   API RSS growth; ``Content-Length: 2147483648`` with a key: time to the 413.
2. Slowloris: ``--slow-connections`` connections with half-sent headers: how they are answered
   (408 after the header timeout, 503 over the connection cap), and the API's open fds at the
   peak and after the timeout; a 2 byte/s upload: seconds until its 408.
3. Uploads: a ~54 MB OBJ of 1.41M faces, two at once, and a ~103 MB one over the face limit:
   peak API RSS while each is uploaded and checked (the worker pool is off, so only the API's
   own memory counts).
4. 20 concurrent uploads against ``TOOTHSEG_MAX_QUEUE_DEPTH=5``: how many are admitted.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_service_probes.py [--slow-connections 3000]

Writes benchmarks/results/service_probes.md.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import os
import platform
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from toothseg_jobs.settings import hash_api_key  # noqa: E402
from toothseg_service.testing import ServerProcess, model_for_tests, upload, write_scan  # noqa: E402

KEY = "probe-key-0123456789abcdef"


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


def fds(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


class Peak:
    """Samples a process's RSS every 20 ms in a thread."""

    def __init__(self, pid: int) -> None:
        self.pid, self.peak, self._stop = pid, rss_mb(pid), threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(0.02):
            self.peak = max(self.peak, rss_mb(self.pid))

    def __enter__(self) -> Peak:
        self._t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._t.join()


def grid_obj(path: Path, n_faces: int) -> Path:
    """An OBJ grid of about ``n_faces`` triangles (written in blocks)."""
    side = int(np.sqrt(n_faces / 2)) + 1
    with open(path, "w") as fh:
        ys, xs = np.mgrid[0:side, 0:side]
        v = np.column_stack([xs.ravel() * 0.1, ys.ravel() * 0.1, np.zeros(side * side)])
        np.savetxt(fh, v, fmt="v %.3f %.3f %.3f")
        i = (ys[:-1, :-1] * side + xs[:-1, :-1]).ravel() + 1
        f = np.concatenate(
            [
                np.column_stack([i, i + 1, i + side]),
                np.column_stack([i + 1, i + side + 1, i + side]),
            ]
        )
        np.savetxt(fh, f[:n_faces], fmt="f %d %d %d")
    return path


def answer(sock: socket.socket, timeout: float) -> bytes:
    sock.settimeout(timeout)
    out = b""
    try:
        while b"\r\n\r\n" not in out:
            d = sock.recv(4096)
            if not d:
                break
            out += d
    except (TimeoutError, ConnectionResetError):
        pass
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--slow-connections", type=int, default=3000)
    p.add_argument(
        "--out", type=Path, default=ROOT / "benchmarks" / "results" / "service_probes.md"
    )
    a = p.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="bench-probes-"))
    env = {
        "TOOTHSEG_DATA_DIR": tmp / "data",
        "TOOTHSEG_MODEL_PATH": model_for_tests(tmp),
        "TOOTHSEG_WORKERS": 0,
        "TOOTHSEG_AUTH_ENABLED": "true",
        "TOOTHSEG_API_KEYS": hash_api_key(KEY),
    }
    srv = ServerProcess(env, tmp / "server.log")
    srv.start(wait_ready=False)
    pid = srv.proc.pid  # type: ignore[union-attr]
    rows: list[tuple[str, str]] = []
    auth = {"Authorization": f"Bearer {KEY}"}
    try:
        # 1. bodies before auth / over the limit
        base = rss_mb(pid)
        s = socket.create_connection(("127.0.0.1", srv.port))
        t0 = time.perf_counter()
        s.sendall(
            b"POST /v1/meshes/0123456789abcdef01234567/partitions HTTP/1.1\r\nHost: x\r\n"
            b"Content-Type: application/json\r\nContent-Length: 63000000\r\n\r\n"
        )
        try:
            s.sendall(b"[" * (63_000_000 - 1) + b"]")
        except OSError:
            pass
        got = answer(s, 30)
        dt = time.perf_counter() - t0
        s.close()
        rows.append(
            (
                "63 MB JSON body, no key",
                f"{got.split(b' ')[1].decode()} after {dt * 1e3:.0f} ms "
                f"(incl. the client's send), API RSS {base:.0f} -> {rss_mb(pid):.0f} MB",
            )
        )
        s = socket.create_connection(("127.0.0.1", srv.port))
        t0 = time.perf_counter()
        s.sendall(
            f"POST /v1/meshes/0123456789abcdef01234567/partitions HTTP/1.1\r\nHost: x\r\n"
            f"Authorization: Bearer {KEY}\r\nContent-Length: 2147483648\r\n\r\n".encode()
        )
        got = answer(s, 30)
        rows.append(
            (
                "Content-Length: 2147483648, valid key",
                f"{got.split(b' ')[1].decode()} after {(time.perf_counter() - t0) * 1e3:.1f} ms",
            )
        )
        s.close()

        # 2. slowloris
        before = fds(pid)
        socks = []
        for _ in range(a.slow_connections):
            try:
                c = socket.create_connection(("127.0.0.1", srv.port), timeout=5)
                c.sendall(b"GET /livez HTTP/1.1\r\nHost: x\r\nX-Slow: ")
                socks.append(c)
            except OSError:
                break
        time.sleep(0.5)
        peak = fds(pid)
        t0 = time.monotonic()
        codes: dict[str, int] = {}
        for c in socks:
            got = answer(c, max(0.1, 15 - (time.monotonic() - t0)))
            code = got.split(b" ")[1].decode() if got.startswith(b"HTTP/1.1") else "closed"
            codes[code] = codes.get(code, 0) + 1
            c.close()
        elapsed = time.monotonic() - t0
        time.sleep(0.5)
        rows.append(
            (
                f"{len(socks)} connections with half-sent headers",
                f"answers {codes}; API fds {before} before, {peak} at the peak, {fds(pid)} after; "
                f"all answered within {elapsed + 0.5:.1f} s",
            )
        )
        s = socket.create_connection(("127.0.0.1", srv.port))
        s.sendall(
            f"POST /v1/jobs HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {KEY}\r\n"
            "Content-Type: multipart/form-data; boundary=b\r\nContent-Length: 100000\r\n\r\n"
            '--b\r\nContent-Disposition: form-data; name="file"; filename="s.ply"\r\n\r\n'.encode()
        )
        s.settimeout(0.5)
        t0, got = time.monotonic(), b""
        while not got and time.monotonic() - t0 < 120:
            try:
                s.sendall(b"xx")
                got = s.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                break
        rows.append(
            (
                "upload at 2 bytes/s",
                f"{got.split(b' ')[1].decode() if got else 'no answer'} "
                f"after {time.monotonic() - t0:.1f} s",
            )
        )
        s.close()

        # 3. big uploads: memory of the API process
        obj = grid_obj(tmp / "big.obj", 1_410_000)
        huge = grid_obj(tmp / "huge.obj", 2_700_000)
        with httpx.Client(base_url=srv.url, timeout=300, headers=auth) as c:
            base = rss_mb(pid)
            with Peak(pid) as pk:
                r = upload(c, obj)
            rows.append(
                (
                    f"{obj.stat().st_size / 1e6:.0f} MB OBJ, "
                    f"{r.json().get('input', {}).get('n_faces')} faces",
                    f"{r.status_code}; API RSS {base:.0f} MB, peak {pk.peak:.0f} MB",
                )
            )

            def up(path: Path) -> int:
                with httpx.Client(base_url=srv.url, timeout=300, headers=auth) as cc:
                    return upload(cc, path).status_code

            with Peak(pid) as pk, cf.ThreadPoolExecutor(2) as ex:
                codes2 = list(ex.map(up, [obj, obj]))
            rows.append(("two of them at once", f"{codes2}; API RSS peak {pk.peak:.0f} MB"))
            with Peak(pid) as pk:
                r = upload(c, huge)
            after = rss_mb(pid)
            rows.append(
                (
                    f"{huge.stat().st_size / 1e6:.0f} MB OBJ over max_faces",
                    f"{r.status_code} {r.json().get('type', '').rsplit('/', 1)[-1]}; API RSS peak "
                    f"{pk.peak:.0f} MB, {after:.0f} MB after",
                )
            )
    finally:
        srv.stop()

    # 4. atomic admission
    srv = ServerProcess(
        {
            "TOOTHSEG_DATA_DIR": tmp / "q",
            "TOOTHSEG_MODEL_PATH": env["TOOTHSEG_MODEL_PATH"],
            "TOOTHSEG_WORKERS": 0,
            "TOOTHSEG_MAX_QUEUE_DEPTH": 5,
        },
        tmp / "q.log",
    )
    srv.start(wait_ready=False)
    try:
        scan = write_scan(tmp / "s.ply", n_faces=3000)

        def go(_: int) -> int:
            with httpx.Client(base_url=srv.url, timeout=60) as c:
                return upload(c, scan).status_code

        with cf.ThreadPoolExecutor(20) as ex:
            codes3 = list(ex.map(go, range(20)))
        rows.append(
            (
                "20 concurrent uploads, MAX_QUEUE_DEPTH=5",
                f"{codes3.count(202)} admitted, {codes3.count(503)} got 503",
            )
        )
    finally:
        srv.stop()
    text = "\n".join(
        [
            "# Service probes of issue 15 (benchmarks/bench_service_probes.py)",
            "",
            f"- machine: {platform.processor() or platform.machine()}, {os.cpu_count()} "
            "CPUs shared with other work; "
            f"Python {platform.python_version()}; default limits (header timeout 10 s, "
            "body timeout 10 s, 8192 B/s minimum, 1000 connections, 1 MiB JSON bodies, 2M faces)",
            "",
            "| probe | result |",
            "|---|---|",
            *[f"| {k} | {v} |" for k, v in rows],
            "",
        ]
    )
    a.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
