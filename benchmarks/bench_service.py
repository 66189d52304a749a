"""Service benchmarks (embedded mode, loopback).  Writes benchmarks/results/service.md.

1. Upload-to-result time for examples/lower_jaw.ply through the HTTP service -- polling
   every 50 ms, one `POST` with `Prefer: wait=60`, and `toothseg.client.Client.segment` --
   next to the CLI (`toothseg segment`, a fresh process) and the warm in-process pipeline
   on the same file.
2. Status-poll latency p50/p99 under an open-loop load of 200 requests/s for a bounded time.
3. RSS of the embedded worker process after 10 and after 100 jobs.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_service.py [--poll-seconds 10] [--jobs 100]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from toothseg_service.testing import (  # noqa: E402
    ServerProcess,  # noqa: E402
    base_env,  # noqa: E402
    model_for_tests,  # noqa: E402
    poll,  # noqa: E402
    upload,  # noqa: E402
    write_scan,  # noqa: E402
)  # noqa: E402

EXAMPLE = ROOT / "examples" / "lower_jaw.ply"


def _ts(iso: str) -> float:
    from datetime import datetime

    return datetime.fromisoformat(iso.replace("Z", "+00:00")).timestamp()


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    k = max(0, min(len(xs) - 1, int(round(q / 100 * (len(xs) - 1)))))
    return xs[k]


def upload_to_result(c: httpx.Client, path: Path) -> tuple[float, dict]:
    t0 = time.perf_counter()
    jid = upload(c, path).json()["id"]
    job = poll(c, jid, timeout_s=300, interval_s=0.05)
    assert job["state"] == "succeeded", job
    r = c.get(f"/v1/jobs/{jid}/result", params={"format": "json"})
    r.raise_for_status()
    return time.perf_counter() - t0, job


def wait_to_result(c: httpx.Client, path: Path) -> tuple[float, dict]:
    """One round trip: POST with ``Prefer: wait=60`` (201 once succeeded), then the JSON."""
    t0 = time.perf_counter()
    r = upload(c, path, headers={"Prefer": "wait=60"})
    assert r.status_code == 201 and r.headers["preference-applied"] == "wait=60", (
        r.status_code,
        r.text,
    )
    job = r.json()
    assert job["state"] == "succeeded", job
    res = c.get(f"/v1/jobs/{job['id']}/result", params={"format": "json"})
    res.raise_for_status()
    return time.perf_counter() - t0, job


def client_time(url: str, path: Path) -> float:
    """``toothseg.client.Client.segment``: upload (JSON only) with ``Prefer: wait``, download,
    parse the local mesh, build the Segmentation."""
    from toothseg.client import Client

    with Client(url) as ts:
        t0 = time.perf_counter()
        seg = ts.segment(path)
        elapsed = time.perf_counter() - t0
    assert len(seg.labels) == seg.mesh.n_vertices
    return elapsed


def cli_time(path: Path, model: Path, out: Path, env: dict[str, str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(
        [
            sys.executable,
            "-m",
            "toothseg.cli",
            "segment",
            str(path),
            "--model",
            str(model),
            "-o",
            str(out),
            "--threads",
            "1",
        ],
        check=True,
        env=env,
        cwd=ROOT,
        capture_output=True,
    )
    return time.perf_counter() - t0


def warm_pipeline_time(path: Path, model: Path, runs: int) -> list[float]:
    from toothseg.auto.pipeline import load_model, segment
    from toothseg.config import PipelineSettings
    from toothseg.export import to_glb_bytes, to_json_bytes

    s = PipelineSettings(onnx_threads=1)
    m = load_model(model, s)
    out: list[float] = []
    if runs == 0:
        segment(str(path), model=m, settings=s)
        return out
    for _ in range(runs):
        t0 = time.perf_counter()
        seg = segment(str(path), model=m, settings=s)
        to_json_bytes(seg)
        to_glb_bytes(seg)
        out.append(time.perf_counter() - t0)
    return out


def poll_load(
    url: str, jid: str, rate: float, seconds: float, threads: int = 4
) -> tuple[list[float], list[float], int]:
    """Open loop: ``threads`` keep-alive clients each send at ``rate / threads`` per second on a
    fixed schedule.  Returns (service latencies, latencies from the scheduled send time —
    which include any queueing behind late requests, i.e. no coordinated omission — errors)."""
    import threading

    lat: list[float] = []
    sched: list[float] = []
    errors = [0]
    lock = threading.Lock()
    t0 = time.perf_counter() + 0.2
    per = rate / threads

    def run(k: int) -> None:
        n = int(per * seconds)
        mine, mine_s, err = [], [], 0
        with httpx.Client(base_url=url, timeout=10) as c:
            for i in range(n):
                due = t0 + (i + k / threads) / per
                now = time.perf_counter()
                if due > now:
                    time.sleep(due - now)
                s = time.perf_counter()
                try:
                    r = c.get(f"/v1/jobs/{jid}")
                    ok = r.status_code == 200
                except httpx.HTTPError:
                    ok = False
                e = time.perf_counter()
                if ok:
                    mine.append(e - s)
                    mine_s.append(e - due)
                else:
                    err += 1
        with lock:
            lat.extend(mine)
            sched.extend(mine_s)
            errors[0] += err

    ts = [threading.Thread(target=run, args=(k,)) for k in range(threads)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    return lat, sched, errors[0]


def worker_rss_kb(data_dir: Path) -> tuple[int, int]:
    con = sqlite3.connect(data_dir / "jobs.sqlite3")
    rows = con.execute("SELECT info FROM workers").fetchall()
    con.close()
    info = json.loads(rows[0][0])
    pid = int(info["pid"])
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return pid, int(line.split()[1])
    raise RuntimeError("no VmRSS")


def _paired(xs: list[float], base: list[float]) -> float:
    """Median over runs of ``x_i / base_i - 1``, in percent (the runs are interleaved)."""
    return 100 * statistics.median(x / b - 1 for x, b in zip(xs, base, strict=True))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--poll-seconds", type=float, default=10.0)
    ap.add_argument("--rate", type=float, default=200.0)
    ap.add_argument("--jobs", type=int, default=100)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--skip-cli", action="store_true", help="leave out the fresh-process CLI runs")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "service.md")
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="bench-service-"))
    model = model_for_tests(tmp)
    env = base_env({})
    data = tmp / "data"
    srv = ServerProcess(
        {
            "TOOTHSEG_DATA_DIR": data,
            "TOOTHSEG_MODEL_PATH": model,
            "TOOTHSEG_WORKERS": 1,
            "TOOTHSEG_MAX_QUEUE_DEPTH": 1000,
            "TOOTHSEG_MAX_JOBS_PER_CHILD": 10_000,
        },
        tmp / "server.log",
    )
    srv.start()
    lines = []
    try:
        with httpx.Client(base_url=srv.url, timeout=60) as c:
            # 1. upload-to-result vs CLI vs warm in-process pipeline
            upload_to_result(c, EXAMPLE)  # warm-up (first job pays lazy imports in the worker)
            wait_to_result(c, EXAMPLE)
            client_time(srv.url, EXAMPLE)
            warm_pipeline_time(EXAMPLE, model, 0)  # warm-up of the in-process pipeline
            svc, waited, via_client, cli, warm, inworker = [], [], [], [], [], []
            for _ in range(args.runs):  # interleaved, so load from other tenants hits all alike
                t, job = upload_to_result(c, EXAMPLE)
                svc.append(t)
                inworker.append(_ts(job["finished_at"]) - _ts(job["started_at"]))
                warm += warm_pipeline_time(EXAMPLE, model, 1)
                waited.append(wait_to_result(c, EXAMPLE)[0])
                via_client.append(client_time(srv.url, EXAMPLE))
                if not args.skip_cli:
                    cli.append(cli_time(EXAMPLE, model, tmp / "cli.json", env))
            svc_m, warm_m = statistics.median(svc), statistics.median(warm)
            wait_m, client_m = statistics.median(waited), statistics.median(via_client)
            cli_m = statistics.median(cli) if cli else float("nan")

            # 2. status polls under open-loop load
            jid = job["id"]
            lat, sched, errors = poll_load(srv.url, jid, args.rate, args.poll_seconds)
            p50, p99 = pct(lat, 50) * 1e3, pct(lat, 99) * 1e3
            s50, s99 = pct(sched, 50) * 1e3, pct(sched, 99) * 1e3

            # 3. worker memory after 10 and 100 jobs (smallest scan)
            small = write_scan(tmp / "small.ply", n_faces=2000, seed=7)
            done = 0
            rss = {}
            for target in (10, args.jobs):
                ids = [upload(c, small).json()["id"] for _ in range(target - done)]
                for i in ids:
                    assert poll(c, i, timeout_s=300, interval_s=0.05)["state"] == "succeeded"
                done = target
                pid, rss[target] = worker_rss_kb(data)
    finally:
        srv.stop()

    cpu = platform.processor() or platform.machine()
    lines += [
        "# Service benchmarks",
        "",
        f"Command: `OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_service.py` "
        f"({time.strftime('%Y-%m-%d %H:%M')}, {os.cpu_count()} CPUs ({cpu}) shared with "
        f"other jobs, embedded mode, 1 worker, onnx threads 1, model `{model.name}`).",
        "",
        "## Upload to result: `examples/lower_jaw.ply` "
        f"({job['input']['n_vertices']} vertices, {job['input']['n_faces']} faces), "
        f"median of {args.runs}",
        "",
        "| path | seconds | over the warm pipeline |",
        "|---|---|---|",
        f"| HTTP service: POST → poll every 50 ms → GET result.json | {svc_m:.3f} | "
        f"{100 * (svc_m / warm_m - 1):+.1f} % |",
        "| HTTP service: POST with `Prefer: wait=60` (201) → GET result.json | "
        f"{wait_m:.3f} | {100 * (wait_m / warm_m - 1):+.1f} % |",
        "| `toothseg.client.Client.segment()` (JSON only, local mesh parsed, "
        f"Segmentation built) | {client_m:.3f} | {100 * (client_m / warm_m - 1):+.1f} % |",
        f"| CLI `toothseg segment` (fresh process) | {cli_m:.3f} | |",
        f"| warm in-process `segment()` + JSON + GLB export | {warm_m:.3f} | |",
        "",
        "Paired (each run against the warm pipeline run next to it, median of the ratios): polling "
        f"{_paired(svc, warm):+.1f} %, `Prefer: wait` {_paired(waited, warm):+.1f} %, "
        f"client {_paired(via_client, warm):+.1f} %.  "
        f"`Prefer: wait` vs polling: {1e3 * (wait_m - svc_m):+.0f} ms "
        f"({100 * (wait_m / svc_m - 1):+.1f} %), "
        "two requests in all instead of one per 50 ms.  Service vs CLI: "
        f"{100 * (svc_m / cli_m - 1):+.1f} %.",
        f"Of the service time, the worker itself (claim → result files written) took a median "
        f"{statistics.median(inworker):.3f} s.  "
        f"Raw: polling {[round(x, 3) for x in svc]}, wait {[round(x, 3) for x in waited]}, "
        f"client {[round(x, 3) for x in via_client]}, CLI {[round(x, 3) for x in cli]}, "
        f"warm {[round(x, 3) for x in warm]}.",
        "",
        f"## Status polls: {args.rate:.0f} req/s open loop for {args.poll_seconds:.0f} s",
        "",
        f"{len(lat)} requests answered, {errors} errors; latency p50 **{p50:.2f} ms**, "
        f"p99 **{p99:.2f} ms**, "
        f"max {max(lat) * 1e3:.1f} ms.  Measured from each request's scheduled send time (includes "
        f"queueing when the load generator falls behind): p50 {s50:.2f} ms, p99 {s99:.2f} ms.  "
        "The load generator (4 keep-alive clients) shares the 2 cores with the server.",
        "",
        "## Worker memory (RSS of the embedded worker process, 2k-face scans)",
        "",
        "| after jobs | RSS MiB |",
        "|---|---|",
        *(f"| {k} | {v / 1024:.1f} |" for k, v in rss.items()),
        "",
        f"Growth from job 10 to job {args.jobs}: "
        f"{(rss[args.jobs] - rss[10]) / 1024:+.1f} MiB (pid {pid}, same process).",
        "",
    ]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
