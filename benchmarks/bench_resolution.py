"""Scanner resolution and noise: accuracy held out by patient fold, and speed per stage.

Three parts (each can be run alone):

``--part heldout``
    For every saved fold model (``python -m toothseg.training.cv``; default
    ``~/.cache/toothseg/cv``), the scans of the patients that fold never saw, as
    released (16k faces) and made finer to 256k faces by two methods (Loop
    subdivision; midpoint subdivision + Taubin smoothing; a non-nested quadric remesh),
    each with 0, 10 and 20 µm
    of Gaussian noise (:mod:`toothseg.eval.variants`).  Scored against the labels carried
    through the subdivision: Eq. 14 with our FDI numbers, the same with the teeth
    matched to the truth, teeth found (IoU > 0.5), DCD.
``--part synthetic``
    Synthetic jaws (exact truth) at 200k and 500k faces with 12 µm of noise, shipped model.
``--part speed``
    Per-stage time (best of ``--repeat``) and peak RSS, each case in a fresh process,
    at 16k, 100k, 250k and 500k faces, real-derived (a real scan remeshed to that
    size, 10 µm noise) and synthetic.
``--part antialias``
    ``proxy_smooth_mm`` 0 against ``--smooth-mm`` with the shipped model: the synthetic
    jaws, and ``--limit`` real scans in every finer / noisier condition (in-sample).

    .venv/bin/python benchmarks/bench_resolution.py --part heldout --models DIR [--run 0]
    .venv/bin/python benchmarks/bench_resolution.py --part synthetic
    .venv/bin/python benchmarks/bench_resolution.py --part speed
    .venv/bin/python benchmarks/bench_resolution.py --part antialias --smooth-mm 0.4 --limit 6

Each part writes its own section file under ``benchmarks/results/``
(``resolution_heldout.md``, ``resolution_synthetic.md``, ``resolution_speed.md``,
``resolution_antialias.md``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "iosseg-train"
RESULTS = ROOT / "benchmarks" / "results"

CONDITIONS: list[tuple[str, int, float]] = [
    ("as released", 0, 0.0),
    ("loop", 256_000, 0.0),
    ("loop", 256_000, 10.0),
    ("loop", 256_000, 20.0),
    ("midpoint", 256_000, 0.0),
    ("midpoint", 256_000, 10.0),
    ("midpoint", 256_000, 20.0),
    ("remesh", 256_000, 0.0),
    ("remesh", 256_000, 10.0),
    ("remesh", 256_000, 20.0),
]


def _score(v: np.ndarray, f: np.ndarray, face_truth: np.ndarray, seg: Any) -> dict[str, float]:
    from toothseg.eval.metrics import evaluate_labels
    from toothseg.geometry.labels import vertex_labels_from_face_labels

    truth = {
        "labels": vertex_labels_from_face_labels(f, face_truth, len(v)),
        "face_labels": face_truth,
    }
    pred = {"labels": seg.labels, "instances": seg.instances, "face_labels": seg.face_labels}
    m = evaluate_labels(v, f, truth, pred)
    return {
        k: float(m[k])
        for k in ("accuracy", "accuracy_instances", "dcd_mm", "teeth_found_iou50", "fdi_correct")
    }


def _cpu() -> str:
    from bench_inference import _cpu_name  # benchmarks/ is on sys.path when run as a script

    return _cpu_name()


def heldout(args: argparse.Namespace) -> str:
    from toothseg.auto.pipeline import load_model, segment
    from toothseg.eval.variants import make_variant
    from toothseg.training.cv import patient_folds, saved_fold_models
    from toothseg.training.dataset import list_scans, load_scan_mesh, read_labels
    from toothseg.types import Mesh

    recs = list_scans(Path(args.data))
    # the patient of a scan as run_cv takes it: the label file's id_patient
    pats = [json.loads(r.label_path.read_text()).get("id_patient") or r.patient for r in recs]
    fold = patient_folds(pats, args.folds, args.seed)
    chosen = (
        [CONDITIONS[int(i)] for i in args.conditions.split(",")] if args.conditions else CONDITIONS
    )
    rows: dict[str, list[dict[str, float]]] = {
        ("as released" if c[1] == 0 else f"{c[0]} {c[1] // 1000}k {c[2]:g} µm"): [] for c in chosen
    }
    per_scan: list[dict[str, Any]] = []
    done = 0
    for k, model in saved_fold_models(args):
        net = load_model(model)
        for rec, fk in zip(recs, fold, strict=True):
            if fk != k or (args.limit and done >= args.limit):
                continue
            done += 1
            mesh = load_scan_mesh(rec.mesh_path)
            lab = read_labels(rec.label_path, mesh.n_vertices, mesh.n_faces)
            fl = np.asarray(lab["face_labels"])
            for ci, (method, faces, sigma) in enumerate(chosen):
                key = list(rows)[ci]
                if faces == 0:
                    v, f, t = mesh.vertices, mesh.faces, fl
                else:
                    var = make_variant(
                        mesh.vertices,
                        mesh.faces,
                        fl,
                        faces,
                        method,
                        sigma,
                        seed=CONDITIONS.index((method, faces, sigma)),
                    )
                    v, f, t = var.vertices, var.faces, var.face_labels
                t0 = time.perf_counter()
                seg = segment(Mesh(v, f), model=net)
                s = _score(v, f, t, seg)
                s["seconds"] = time.perf_counter() - t0
                rows[key].append(s)
                per_scan.append({"fold": k, "scan": rec.name, "condition": key, **s})
                print(
                    f"fold {k} {rec.name} {key}: "
                    f"{json.dumps({a: round(b, 4) for a, b in s.items()})}",
                    flush=True,
                )
    lines = [
        "# Held out by patient fold: scans at scanner resolution and noise",
        "",
        f"Fold models from `{args.models}` (folds {sorted({r['fold'] for r in per_scan})}); "
        f"{len({r['scan'] for r in per_scan})} held-out scans; CPU: {_cpu()}.",
        "Rerun: `.venv/bin/python benchmarks/bench_resolution.py --part heldout --models DIR`",
        "",
        "Bars (issue: 256k faces, two remeshing methods, 0/10/20 µm): teeth matched ≥ "
        "98.0 %, teeth found ≥ 98 %, DCD ≤ 0.15 mm.",
        "",
        "| input | scans | Eq. 14 (our FDI) | teeth matched | worst matched | teeth "
        "found | DCD mm | FDI correct | s/scan |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for key, rs in rows.items():
        if not rs:
            continue
        a = {m: np.array([r[m] for r in rs]) for m in rs[0]}
        dcd = a["dcd_mm"][np.isfinite(a["dcd_mm"])]
        lines.append(
            f"| {key} | {len(rs)} | {a['accuracy'].mean() * 100:.2f} % | "
            f"{a['accuracy_instances'].mean() * 100:.2f} % | "
            f"{a['accuracy_instances'].min() * 100:.2f} % | "
            f"{a['teeth_found_iou50'].mean() * 100:.1f} % | "
            f"{dcd.mean():.3f} | {a['fdi_correct'].mean() * 100:.1f} % | "
            f"{a['seconds'].mean():.1f} |"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(per_scan, indent=1))
    return "\n".join(lines) + "\n"


def _synthetic_jaws() -> Any:
    """The synthetic cases of ``--part synthetic`` / ``antialias``: (jaw, seed, labelled jaw,
    its vertices with 12 µm of noise) at 200k and 500k faces."""
    from toothseg.eval.synthetic import make_jaw
    from toothseg.eval.variants import add_noise

    for n in (200_000, 500_000):
        for jaw, seed in (("lower", 11), ("upper", 12), ("lower", 13)):
            sj = make_jaw(jaw, n_faces=n, seed=seed, rotate=True, crowding=0.5)
            yield jaw, seed, sj, add_noise(sj.mesh.vertices, 12.0, seed)


def synthetic(args: argparse.Namespace) -> str:
    from toothseg.auto.pipeline import load_model, segment
    from toothseg.types import Mesh

    net = load_model()
    lines = [
        "# Synthetic jaws at scanner resolution, 12 µm noise (shipped model)",
        "",
        f"CPU: {_cpu()}. Rerun: `.venv/bin/python benchmarks/bench_resolution.py --part synthetic`",
        "",
        "Bar: ≥ 99.0 %, DCD ≤ 0.06 mm.",
        "",
        "| faces | jaw | Eq. 14 | teeth matched | teeth found | DCD mm | FDI correct | s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for jaw, seed, sj, v in _synthetic_jaws():
        t0 = time.perf_counter()
        seg = segment(Mesh(v, sj.mesh.faces), model=net)
        dt = time.perf_counter() - t0
        s = _score(v, sj.mesh.faces, sj.face_labels, seg)
        lines.append(
            f"| {sj.mesh.n_faces} | {jaw} (seed {seed}) | {s['accuracy'] * 100:.2f} "
            f"% | {s['accuracy_instances'] * 100:.2f} % | "
            f"{s['teeth_found_iou50'] * 100:.0f} % | {s['dcd_mm']:.3f} | "
            f"{s['fdi_correct'] * 100:.0f} % | {dt:.1f} |"
        )
        print(lines[-1], flush=True)
    return "\n".join(lines) + "\n"


def antialias(args: argparse.Namespace) -> str:
    """A/B of ``proxy_smooth_mm`` (0 against ``--smooth-mm``) with the shipped model.

    The synthetic jaws of :func:`synthetic`, and ``--limit`` real scans (every 20th from the
    4th) in the finer / noisier conditions. The real rows are **in-sample**: the shipped model
    was trained on all 120 scans (without anti-aliasing), so they only say whether the option
    breaks what the model knows.
    """
    from toothseg.auto.pipeline import load_model, segment
    from toothseg.config import PipelineSettings
    from toothseg.eval.variants import make_variant
    from toothseg.training.dataset import list_scans, load_scan_mesh, read_labels
    from toothseg.types import Mesh

    net = load_model()
    sm = float(args.smooth_mm)
    both = (PipelineSettings(proxy_smooth_mm=0.0), PipelineSettings(proxy_smooth_mm=sm))
    lines = [
        f"# Anti-aliasing before the proxy: `proxy_smooth_mm` 0 against {sm:g} (shipped model)",
        "",
        f"CPU: {_cpu()}. Rerun: `.venv/bin/python benchmarks/bench_resolution.py --part "
        f"antialias --smooth-mm {sm:g} --limit {args.limit}`",
        "",
        "## Synthetic jaws, 12 µm noise",
        "",
        "| faces | jaw | Eq. 14 off -> on | DCD mm off -> on | teeth found off -> on |",
        "|---|---|---|---|---|",
    ]
    for jaw, seed, sj, v in _synthetic_jaws():
        a, b = (
            _score(
                v,
                sj.mesh.faces,
                sj.face_labels,
                segment(Mesh(v, sj.mesh.faces), model=net, settings=st),
            )
            for st in both
        )
        lines.append(
            f"| {sj.mesh.n_faces} | {jaw} (seed {seed}) | {a['accuracy'] * 100:.2f} -> "
            f"{b['accuracy'] * 100:.2f} % | {a['dcd_mm']:.3f} -> {b['dcd_mm']:.3f} | "
            f"{a['teeth_found_iou50'] * 100:.0f} -> {b['teeth_found_iou50'] * 100:.0f} % |"
        )
        print(lines[-1], flush=True)
    recs = list_scans(Path(args.data))[3::20][: args.limit or 6]
    conds = [c for c in CONDITIONS if c[1]]
    rows: dict[tuple[str, int, float], list[tuple[dict[str, float], dict[str, float]]]] = {}
    for rec in recs:
        mesh = load_scan_mesh(rec.mesh_path)
        fl = np.asarray(read_labels(rec.label_path, mesh.n_vertices, mesh.n_faces)["face_labels"])
        for c in conds:
            var = make_variant(
                mesh.vertices, mesh.faces, fl, c[1], c[0], c[2], seed=CONDITIONS.index(c)
            )
            m = Mesh(var.vertices, var.faces)
            ab = tuple(
                _score(var.vertices, var.faces, var.face_labels, segment(m, model=net, settings=st))
                for st in both
            )
            rows.setdefault(c, []).append(ab)  # type: ignore[arg-type]
            print(rec.name, c, [round(x["dcd_mm"], 3) for x in ab], flush=True)
    lines += [
        "",
        f"## Real scans made finer / noisier, in-sample ({', '.join(r.name for r in recs)})",
        "",
        "| condition | teeth matched off -> on | teeth found off -> on | DCD mm off -> on |",
        "|---|---|---|---|",
    ]
    for c, ab in rows.items():

        def mean(k: str, i: int, ab: list = ab) -> float:
            return float(np.mean([x[i][k] for x in ab]))

        acc0, acc1 = mean("accuracy_instances", 0) * 100, mean("accuracy_instances", 1) * 100
        fd0, fd1 = mean("teeth_found_iou50", 0) * 100, mean("teeth_found_iou50", 1) * 100
        lines.append(
            f"| {c[0]} {c[1] // 1000}k {c[2]:g} µm | {acc0:.2f} -> {acc1:.2f} % | "
            f"{fd0:.1f} -> {fd1:.1f} % | {mean('dcd_mm', 0):.3f} -> {mean('dcd_mm', 1):.3f} |"
        )
    return "\n".join(lines) + "\n"


SPEED_CHILD = r"""
import json, resource, sys, time
from pathlib import Path
import numpy as np
from toothseg.auto.pipeline import load_model, segment
from toothseg.io.mesh_io import load_mesh
path, repeat = sys.argv[1], int(sys.argv[2])
net = load_model()
mesh = load_mesh(path)
segment(mesh, model=net)
runs = []
for _ in range(repeat):
    t0 = time.perf_counter()
    seg = segment(mesh, model=net)
    runs.append((time.perf_counter() - t0, seg.timings_ms))
best = min(runs, key=lambda r: r[0])
# VmHWM, not ru_maxrss: ru_maxrss keeps the forked parent's size across exec
hwm = [ln for ln in open("/proc/self/status") if ln.startswith("VmHWM")]
rss = (
    int(hwm[0].split()[1]) / 1024
    if hwm
    else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
)
print(json.dumps({"wall_s": best[0], "stages": best[1], "peak_rss_mb": rss, "faces": mesh.n_faces}))
"""


def _write_ply(path: Path, v: np.ndarray, f: np.ndarray) -> None:
    import trimesh

    path.write_bytes(
        trimesh.Trimesh(v, f, process=False).export(file_type="ply", encoding="binary")
    )


def speed(args: argparse.Namespace) -> str:
    from toothseg.eval.synthetic import make_jaw
    from toothseg.eval.variants import add_noise, make_variant
    from toothseg.io.mesh_io import load_mesh
    from toothseg.training.dataset import read_labels

    sizes = (16_000, 100_000, 250_000, 500_000)
    cases = []
    with tempfile.TemporaryDirectory() as tmp:
        real = DATA / "007_U.ply"
        if real.exists():
            mesh = load_mesh(real)
            fl = np.asarray(
                read_labels(real.with_suffix(".json"), mesh.n_vertices, mesh.n_faces)["face_labels"]
            )
            for n in sizes:
                if n <= mesh.n_faces:
                    cases.append((f"real 007_U, {mesh.n_faces // 1000}k as released", real))
                    continue
                var = make_variant(mesh.vertices, mesh.faces, fl, n, "remesh", 10.0)
                p = Path(tmp) / f"real{n}.ply"
                _write_ply(p, var.vertices, var.faces)
                cases.append((f"real 007_U remeshed to {var.n_faces // 1000}k, 10 µm", p))
        for n in sizes:
            sj = make_jaw("lower", n_faces=n, seed=1)
            p = Path(tmp) / f"syn{n}.ply"
            _write_ply(
                p,
                add_noise(sj.mesh.vertices, 10.0, 1) if n > 20_000 else sj.mesh.vertices,
                sj.mesh.faces,
            )
            cases.append((f"synthetic lower {n // 1000}k" + (", 10 µm" if n > 20_000 else ""), p))
        env = dict(os.environ, OMP_NUM_THREADS="2")
        rows = []
        for name, p in cases:
            out = subprocess.run(
                [sys.executable, "-c", SPEED_CHILD, str(p), str(args.repeat)],
                capture_output=True,
                text=True,
                env=env,
                check=True,
            )
            r = json.loads(out.stdout.strip().splitlines()[-1])
            rows.append((name, r))
            print(name, json.dumps(r), flush=True)
    stages = [
        "proxy",
        "repair",
        "curvature",
        "parameterize",
        "geometry_image",
        "inference",
        "backproject",
        "refine",
        "fdi",
        "full_resolution",
        "labels",
    ]
    lines = [
        "# Speed per stage at scanner resolution",
        "",
        f"2 threads, best of {args.repeat} after a warm-up, each case in a fresh "
        f"process (model loaded once); CPU: {_cpu()}.",
        "In-library time of `segment()` on a loaded mesh (file parsing excluded). Rerun:",
        "`.venv/bin/python benchmarks/bench_resolution.py --part speed`",
        "",
        "Bars: ≤ 2.5 s at 250k faces, ≤ 6 s and ≤ 1.5 GB peak at 500k; goal ≤ 1.2 s at 250k.",
        "",
        "| case | faces | total s | " + " | ".join(stages) + " | peak RSS MB |",
        "|---|---|---|" + "---|" * len(stages) + "---|",
    ]
    for name, r in rows:
        st = r["stages"]
        lines.append(
            f"| {name} | {r['faces']} | {r['wall_s']:.2f} | "
            + " | ".join(f"{st.get(s, 0):.0f}" if s in st else "-" for s in stages)
            + f" | {r['peak_rss_mb']:.0f} |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    from toothseg.training.cv import add_fold_model_arguments

    ap = argparse.ArgumentParser()
    ap.add_argument("--part", choices=["heldout", "synthetic", "speed", "antialias"], required=True)
    ap.add_argument("--smooth-mm", type=float, default=0.4, help="--part antialias: the scale")
    add_fold_model_arguments(ap, str(DATA))
    ap.add_argument("--limit", type=int, default=0, help="held-out scans at most (0 = all)")
    ap.add_argument(
        "--conditions", default="", help="indices into CONDITIONS, e.g. 0,1,4 (default all)"
    )
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", default=None)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    parts = {"heldout": heldout, "synthetic": synthetic, "speed": speed, "antialias": antialias}
    text = parts[args.part](args)
    out = Path(args.out) if args.out else RESULTS / f"resolution_{args.part}.md"
    out.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
