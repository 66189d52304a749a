"""Oracle-mask accuracy: ground-truth masks, shrunk as for training, pushed through
back-projection and refinement — paper 000's refinement ablation (Eq. 10-11 vs 12-13).

    .venv/bin/python benchmarks/bench_oracle.py [--limit 120] [--synthetic 3] [--shrink 2]

Writes benchmarks/results/oracle.md.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "iosseg-train"


def score(mesh, truth: dict, seg) -> dict:
    from toothseg.eval.metrics import evaluate_labels

    pred = {
        "labels": seg.labels.tolist(),
        "instances": seg.instances.tolist(),
        "face_labels": seg.face_labels.tolist(),
    }
    return evaluate_labels(mesh.vertices, mesh.faces, truth, pred)


def run(cases, capacity: str, shrink: int) -> list[dict]:
    from toothseg.auto.pipeline import segment
    from toothseg.config import PipelineSettings

    settings = PipelineSettings(capacity=capacity)
    rows = []
    for name, mesh, truth in cases:
        t0 = time.perf_counter()
        seg = segment(
            mesh,
            settings=settings,
            jaw=truth["jaw"],
            oracle_face_labels=np.asarray(truth["face_labels"]),
            oracle_shrink_px=shrink,
        )
        s = score(mesh, truth, seg)
        s["name"], s["seconds"] = name, time.perf_counter() - t0
        rows.append(s)
        print(
            f"{capacity:9s} {name:12s} acc_inst={s['accuracy_instances']:.4f} "
            f"acc={s['accuracy']:.4f} dcd={s['dcd_mm']:.3f} t={s['seconds']:.2f}s",
            flush=True,
        )
    return rows


def summarise(rows: list[dict]) -> str:
    acc = np.array([r["accuracy"] for r in rows])
    acc_i = np.array([r["accuracy_instances"] for r in rows])
    dcd = np.array([r["dcd_mm"] for r in rows])
    return (
        f"{acc_i.mean() * 100:.2f}% (worst {acc_i.min() * 100:.2f}%) / "
        f"{acc.mean() * 100:.2f}% (worst {acc.min() * 100:.2f}%) / "
        f"{dcd.mean():.3f} mm (worst {dcd.max():.3f})"
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--limit", type=int, default=120)
    ap.add_argument("--synthetic", type=int, default=3)
    ap.add_argument("--faces", type=int, default=200_000)
    ap.add_argument("--shrink", type=int, default=2)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "oracle.md"))
    args = ap.parse_args()
    from toothseg.eval.synthetic import make_jaw, to_teeth3ds
    from toothseg.io.mesh_io import load_mesh

    real = []
    for ply in sorted(DATA.glob("*.ply"))[: args.limit]:
        real.append((ply.stem, load_mesh(ply), json.loads(ply.with_suffix(".json").read_text())))
    syn = []
    for i in range(args.synthetic):
        j = make_jaw("lower" if i % 2 == 0 else "upper", n_faces=args.faces, seed=100 + i)
        syn.append((f"syn{i}-{j.jaw}", j.mesh, to_teeth3ds(j)))
    lines = [
        "# Oracle-mask accuracy (area-weighted accuracy, Eq. 14; DCD)",
        "",
        f"Shrink {args.shrink} px, then back-projection + refinement. Rerun: "
        f"`.venv/bin/python benchmarks/bench_oracle.py --limit {args.limit} --synthetic "
        f"{args.synthetic}`",
        "",
        "Each cell: area accuracy with each tooth matched to its true tooth (the segmentation "
        "itself) / area accuracy with our FDI numbering (Eq. 14 as is) / DCD; mean (worst scan).",
        "",
        "| set | curvature capacity (Eq. 12-13) | FCC capacity (Eq. 10-11) |",
        "|---|---|---|",
    ]
    for label, cases in (
        (f"real scans ({len(real)})", real),
        (f"synthetic {args.faces // 1000}k ({len(syn)})", syn),
    ):
        if not cases:
            continue
        a = run(cases, "curvature", args.shrink)
        b = run(cases, "fcc", args.shrink)
        lines.append(f"| {label} | {summarise(a)} | {summarise(b)} |")
    text = "\n".join(lines) + "\n"
    Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
