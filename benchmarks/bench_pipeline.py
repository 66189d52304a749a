"""Per-stage time and peak memory of the whole pipeline.

Cases: a 16k-face real scan (``../shared/data/iosseg-train``) and a 200k-face
synthetic scan.  Each case runs in a fresh process so that its peak RSS is its
own; the oracle mask stands in for the model when no model is shipped.

    .venv/bin/python benchmarks/bench_pipeline.py [--repeat 3]
        [--out benchmarks/results/pipeline.md]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "data" / "iosseg-train" / "007_U.ply"

CHILD = r"""
import json, resource, sys, time
import numpy as np
from toothseg.auto.pipeline import segment
from toothseg.auto.inference import default_model_path
path, truth, repeat, use_model = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4] == "1"
oracle = None
if not use_model:
    oracle = np.asarray(json.load(open(truth))["face_labels"])
runs = []
for _ in range(repeat):
    t0 = time.perf_counter()
    seg = segment(path, oracle_face_labels=oracle)
    runs.append((time.perf_counter() - t0, seg.timings_ms))
best = min(runs, key=lambda r: r[0])
rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps({"wall_s": best[0], "stages": best[1], "peak_rss_mb": rss,
                  "faces": int(seg.mesh.n_faces), "model": seg.model["name"]}))
"""


def run_case(path: Path, truth: Path, repeat: int, use_model: bool) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="2")
    out = subprocess.run(
        [
            sys.executable,
            "-c",
            CHILD,
            str(path),
            str(truth),
            str(repeat),
            "1" if use_model else "0",
        ],
        capture_output=True,
        text=True,
        env=env,
        check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--faces", type=int, default=200_000)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "pipeline.md"))
    args = ap.parse_args()
    import trimesh

    from toothseg.auto.inference import default_model_path
    from toothseg.eval.synthetic import make_jaw, to_teeth3ds

    use_model = default_model_path() is not None
    cases = []
    with tempfile.TemporaryDirectory() as tmp:
        if REAL.exists():
            cases.append(("real 007_U (16k faces)", REAL, REAL.with_suffix(".json")))
        jaw = make_jaw("lower", n_faces=args.faces, seed=1)
        syn = Path(tmp) / "syn.ply"
        trimesh.Trimesh(jaw.mesh.vertices, jaw.mesh.faces, process=False).export(syn)
        (Path(tmp) / "syn.json").write_text(json.dumps(to_teeth3ds(jaw)))
        cases.append(
            (f"synthetic lower ({jaw.mesh.n_faces // 1000}k faces)", syn, Path(tmp) / "syn.json")
        )
        rows = [(name, run_case(p, t, args.repeat, use_model)) for name, p, t in cases]
    stages = list(rows[0][1]["stages"])
    lines = [
        "# Pipeline speed and memory",
        "",
        f"2 cores, best of {args.repeat}; mask from: "
        f"{'shipped model' if use_model else 'oracle (no model shipped)'}.",
        "Rerun: `.venv/bin/python benchmarks/bench_pipeline.py`",
        "",
        "| stage (ms) | " + " | ".join(n for n, _ in rows) + " |",
        "|---|" + "---|" * len(rows),
    ]
    for st in stages:
        lines.append(
            f"| {st} | " + " | ".join(f"{r['stages'].get(st, 0):.0f}" for _, r in rows) + " |"
        )
    lines.append("| **wall (s)** | " + " | ".join(f"{r['wall_s']:.2f}" for _, r in rows) + " |")
    lines.append(
        "| **peak RSS (MB)** | " + " | ".join(f"{r['peak_rss_mb']:.0f}" for _, r in rows) + " |"
    )
    text = "\n".join(lines) + "\n"
    Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
