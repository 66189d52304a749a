"""Status-poll latency under load, idle and while jobs run, in embedded and Celery mode.

For each mode: start the service (embedded: ``toothseg serve`` with ``--workers`` worker
processes; celery: the API alone plus one ``celery -A toothseg_worker worker`` with that
concurrency,
against the Redis on 127.0.0.1:6379), then

1. **idle**: ``--rate`` status polls per second (open loop, 4 keep-alive clients) for
   ``--seconds``;
2. **busy**: the same while a feeder keeps ``--inflight`` jobs queued or running the whole time.

Reports p50 / p99 of the service latency and of the latency from the scheduled send time
(which counts queueing behind late requests: no coordinated omission), errors, and jobs done.
Goal of issue 15: p99 <= 50 ms, 0 errors.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_service_load.py [--seconds 60] [--rate 200]
        [--inflight 4] [--workers 4] [--modes embedded,celery]

Writes benchmarks/results/service_load.md.
"""

from __future__ import annotations

import argparse
import os
import platform
import signal
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_service import pct, poll_load  # noqa: E402

from toothseg_service.testing import (  # noqa: E402
    CeleryWorkerProcess,  # noqa: E402
    ServerProcess,  # noqa: E402
    model_for_tests,  # noqa: E402
    upload,  # noqa: E402
    write_scan,  # noqa: E402
)  # noqa: E402


def feeder(url: str, scan: Path, inflight: int, stop: threading.Event, done: list[int]) -> None:
    """Keep ``inflight`` jobs queued or running until ``stop``."""
    active: set[str] = set()
    with httpx.Client(base_url=url, timeout=60) as c:
        while not stop.is_set():
            for jid in list(active):
                if c.get(f"/v1/jobs/{jid}").json()["state"] in ("succeeded", "failed", "canceled"):
                    active.discard(jid)
                    done[0] += 1
            while len(active) < inflight:
                r = upload(c, scan)
                if r.status_code != 202:
                    break
                active.add(r.json()["id"])
            stop.wait(0.2)


def measure(url: str, probe_id: str, rate: float, seconds: float) -> dict:
    lat, sched, errors = poll_load(url, probe_id, rate, seconds)
    return {
        "n": len(lat),
        "errors": errors,
        "p50": pct(lat, 50) * 1e3,
        "p99": pct(lat, 99) * 1e3,
        "s99": pct(sched, 99) * 1e3,
    }


def run_mode(
    mode: str, a: argparse.Namespace, tmp: Path, scan: Path, model: Path
) -> list[tuple[str, dict, int]]:
    d = tmp / mode
    env = {
        "TOOTHSEG_DATA_DIR": d / "data",
        "TOOTHSEG_MODEL_PATH": model,
        "TOOTHSEG_MAX_QUEUE_DEPTH": 1000,
        "TOOTHSEG_WORKERS": a.workers,
    }
    prefix = f"bench-{uuid.uuid4().hex[:8]}:"
    if mode == "celery":
        env.update(
            {"TOOTHSEG_BROKER_URL": "redis://127.0.0.1:6379/12", "TOOTHSEG_REDIS_PREFIX": prefix}
        )
    srv = ServerProcess(env, tmp / f"{mode}.log")
    srv.start(wait_ready=mode == "embedded", timeout_s=120)
    out = []
    extra: list[CeleryWorkerProcess] = []
    try:
        if mode == "celery":
            # one solo-pool Celery worker process per --workers
            extra = [
                CeleryWorkerProcess(
                    env, tmp / f"celery-worker{i}.log", name=f"bench{i}-{uuid.uuid4().hex[:6]}"
                ).start()
                for i in range(a.workers)
            ]
            srv.wait("/readyz", timeout_s=120)
        with httpx.Client(base_url=srv.url, timeout=60) as c:
            probe = upload(c, scan).json()["id"]
            deadline = time.monotonic() + 120
            while (
                time.monotonic() < deadline
                and c.get(f"/v1/jobs/{probe}").json()["state"] != "succeeded"
            ):
                time.sleep(0.2)
        out.append(("idle", measure(srv.url, probe, a.rate, a.seconds), 0))
        stop, done = threading.Event(), [0]
        t = threading.Thread(
            target=feeder, args=(srv.url, scan, a.inflight, stop, done), daemon=True
        )
        t.start()
        time.sleep(3.0)  # let the jobs start
        busy = measure(srv.url, probe, a.rate, a.seconds)
        stop.set()
        t.join(30)
        out.append((f"{a.inflight} jobs in flight", busy, done[0]))
    finally:
        srv.stop()
        for w in extra:
            w.kill(signal.SIGKILL)
        if mode == "celery":
            import redis

            r = redis.Redis(host="127.0.0.1", port=6379, db=12)
            for k in r.scan_iter(match=prefix + "*", count=500):
                r.delete(k)
            r.close()
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--rate", type=float, default=200.0)
    p.add_argument("--inflight", type=int, default=4)
    p.add_argument("--workers", type=int, default=4)
    p.add_argument("--faces", type=int, default=8000, help="faces of the scans the jobs segment")
    p.add_argument("--modes", default="embedded,celery")
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "service_load.md")
    a = p.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="bench-load-"))
    model = model_for_tests(tmp)
    scan = write_scan(tmp / "scan.ply", n_faces=a.faces, seed=4)
    rows = []
    for mode in a.modes.split(","):
        for phase, m, done in run_mode(mode, a, tmp, scan, model):
            rows.append(
                f"| {mode} | {phase} | {m['n']} | {m['errors']} | {m['p50']:.1f} | "
                f"{m['p99']:.1f} | {m['s99']:.1f} | {done} |"
            )
            print(rows[-1], flush=True)
    text = "\n".join(
        [
            "# Service load (benchmarks/bench_service_load.py)",
            "",
            f"- machine: {platform.processor() or platform.machine()}, {os.cpu_count()} "
            f"CPUs shared with other work; Python {platform.python_version()}",
            f"- {a.rate:g} status polls/s for {a.seconds:g} s per phase (4 keep-alive "
            "clients, open loop); "
            f"{a.workers} worker processes; jobs segment a {a.faces}-face synthetic scan",
            "- goal (issue 15): p99 <= 50 ms, 0 errors",
            "",
            "| mode | phase | polls | errors | p50 ms | p99 ms | p99 from schedule ms | "
            "jobs done |",
            "|---|---|---:|---:|---:|---:|---:|---:|",
            *rows,
            "",
        ]
    )
    a.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
