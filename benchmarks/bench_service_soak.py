"""Soak: ``--jobs`` jobs (default 1000) through the embedded server, back to back.

Every ``--every`` jobs it samples the RSS and open file descriptors of the API process and of
its worker process(es), and at the end checks that every job reached a terminal state.  A
flat service shows no growth between the samples after warm-up (the first sample).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_service_soak.py [--jobs 1000] [--inflight 4]

Writes benchmarks/results/service_soak.md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sqlite3
import sys
import tempfile
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from toothseg_service.testing import ServerProcess, model_for_tests, upload, write_scan  # noqa: E402

TERMINAL = ("succeeded", "failed", "canceled")


def proc_stats(pid: int) -> tuple[float, int]:
    rss = 0.0
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            rss = int(line.split()[1]) / 1024
    return rss, len(os.listdir(f"/proc/{pid}/fd"))


def worker_pids(data: Path) -> list[int]:
    con = sqlite3.connect(data / "jobs.sqlite3")
    rows = con.execute("SELECT info FROM workers WHERE expires_at > ?", (time.time(),)).fetchall()
    con.close()
    return sorted(int(json.loads(r[0])["pid"]) for r in rows)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--jobs", type=int, default=1000)
    p.add_argument("--every", type=int, default=100)
    p.add_argument("--inflight", type=int, default=4)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--faces", type=int, default=2000)
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "service_soak.md")
    a = p.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="bench-soak-"))
    data = tmp / "data"
    scans = [write_scan(tmp / f"s{i}.ply", n_faces=a.faces, seed=30 + i) for i in range(4)]
    srv = ServerProcess(
        {
            "TOOTHSEG_DATA_DIR": data,
            "TOOTHSEG_MODEL_PATH": model_for_tests(tmp),
            "TOOTHSEG_WORKERS": a.workers,
            "TOOTHSEG_MAX_QUEUE_DEPTH": 1000,
            "TOOTHSEG_MAX_JOBS_PER_CHILD": 100_000,
        },
        tmp / "server.log",
    )
    srv.start(timeout_s=120)
    api_pid = srv.proc.pid  # type: ignore[union-attr]
    samples, ids, states = [], [], {}
    t0 = time.monotonic()
    try:
        with httpx.Client(base_url=srv.url, timeout=60) as c:
            active: set[str] = set()
            submitted = 0
            while submitted < a.jobs or active:
                while submitted < a.jobs and len(active) < a.inflight:
                    r = upload(c, scans[submitted % len(scans)])
                    if r.status_code != 202:
                        time.sleep(0.2)
                        break
                    active.add(r.json()["id"])
                    ids.append(r.json()["id"])
                    submitted += 1
                for jid in list(active):
                    st = c.get(f"/v1/jobs/{jid}").json()["state"]
                    if st in TERMINAL:
                        active.discard(jid)
                        states[jid] = st
                finished = len(states)
                if (
                    finished
                    and finished % a.every == 0
                    and (not samples or samples[-1]["jobs"] != finished)
                ):
                    api = proc_stats(api_pid)
                    workers = [proc_stats(pid) for pid in worker_pids(data)]
                    samples.append(
                        {
                            "jobs": finished,
                            "t": time.monotonic() - t0,
                            "api_rss": api[0],
                            "api_fd": api[1],
                            "worker_rss": sum(w[0] for w in workers),
                            "worker_fd": sum(w[1] for w in workers),
                        }
                    )
                    print(samples[-1], flush=True)
                time.sleep(0.05)
            final = {jid: c.get(f"/v1/jobs/{jid}").json()["state"] for jid in ids}
    finally:
        srv.stop()
    counts = {s: sum(1 for v in final.values() if v == s) for s in ("queued", "running", *TERMINAL)}
    first, last = samples[0], samples[-1]
    lines = [
        "# Service soak (benchmarks/bench_service_soak.py)",
        "",
        f"- machine: {platform.processor() or platform.machine()}, {os.cpu_count()} "
        f"CPUs shared with other work; Python {platform.python_version()}",
        f"- {a.jobs} jobs ({a.faces}-face synthetic scans) through `toothseg serve` "
        f"(embedded, {a.workers} worker), {a.inflight} in flight; {last['t']:.0f} s",
        f"- final states: {counts}; every job terminal: "
        f"{counts['queued'] + counts['running'] == 0}",
        f"- growth from {first['jobs']} to {last['jobs']} jobs: API RSS "
        f"{last['api_rss'] - first['api_rss']:+.1f} MB, "
        f"API fds {last['api_fd'] - first['api_fd']:+d}, worker RSS "
        f"{last['worker_rss'] - first['worker_rss']:+.1f} MB, "
        f"worker fds {last['worker_fd'] - first['worker_fd']:+d}",
        "",
        "| jobs done | s | API RSS MB | API fds | worker RSS MB | worker fds |",
        "|---:|---:|---:|---:|---:|---:|",
        *[
            f"| {s['jobs']} | {s['t']:.0f} | {s['api_rss']:.1f} | {s['api_fd']} | "
            f"{s['worker_rss']:.1f} | {s['worker_fd']} |"
            for s in samples
        ],
        "",
    ]
    text = "\n".join(lines)
    a.out.write_text(text)
    print(text)
    return 0 if counts["queued"] + counts["running"] == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
