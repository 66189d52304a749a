"""End-to-end numbering scores: the whole pipeline with the U-Net, FDI numbers from the
learned classifier of each scan's held-out patient fold.

No held-out U-Net fold models exist in this checkout (``~/.cache/toothseg/cv`` is empty),
so the segmentation comes from the **shipped U-Net, which saw all 120 scans in
training: the segmentation part is in-sample**. The FDI classifier is the fold model
of ``benchmarks/bench_fdi.py`` (``~/.cache/toothseg/fdi_cv/fold{k}.npz``) that never saw
the scan's patient; ``--shipped`` numbers with the shipped classifier instead.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_fdi_e2e.py [--limit N] [--out FILE]

Scores per scan (:func:`toothseg.eval.metrics.evaluate_labels`): Eq. 14 with our numbers,
Eq. 14 with teeth matched to the truth, official TSA / TLA / TIR and their mean (the
challenge score). Writes benchmarks/results/fdi_e2e.md.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "iosseg-train"
CV_DIR = Path.home() / ".cache" / "toothseg" / "fdi_cv"


def main() -> None:
    from toothseg.auto.fdi_model import ToothClassifier
    from toothseg.auto.pipeline import load_model, segment
    from toothseg.eval.metrics import evaluate_labels
    from toothseg.training.cv import patient_folds
    from toothseg.training.dataset import list_scans, load_scan_mesh, read_labels

    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=str(DATA))
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--shipped", action="store_true", help="number with the shipped classifier")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "fdi_e2e.md"))
    args = ap.parse_args()
    recs = list_scans(Path(args.data))
    fold = patient_folds([r.patient for r in recs], 5, 0)
    clfs = (
        None
        if args.shipped
        else {k: ToothClassifier.load(CV_DIR / f"fold{k}.npz") for k in range(5)}
    )
    net = load_model()
    rows = []
    t0 = time.time()
    for i, rec in enumerate(recs[: args.limit]):
        mesh = load_scan_mesh(rec.mesh_path)
        lab = read_labels(rec.label_path, mesh.n_vertices, mesh.n_faces)
        seg = segment(mesh, model=net, fdi_model=None if clfs is None else clfs[int(fold[i])])
        truth = {"labels": lab["labels"], "face_labels": lab["face_labels"]}
        doc = json.loads(Path(rec.label_path).read_text())
        if "instances" in doc:
            truth["instances"] = np.asarray(doc["instances"], np.int64)
        pred = {"labels": seg.labels, "instances": seg.instances, "face_labels": seg.face_labels}
        m = evaluate_labels(mesh.vertices, mesh.faces, truth, pred)
        r = {
            k: float(m[k])
            for k in ("accuracy", "accuracy_instances", "TSA", "TLA", "TIR", "fdi_correct")
        }
        r.update(
            name=rec.name,
            fold=int(fold[i]),
            numbering_confidence=seg.numbering_confidence,
            score=(r["TSA"] + r["TLA"] + r["TIR"]) / 3,
        )
        rows.append(r)
        print(
            f"{rec.name} acc={r['accuracy']:.4f} inst={r['accuracy_instances']:.4f} "
            f"TIR={r['TIR']:.3f} nc={seg.numbering_confidence:.3f} ({time.time() - t0:.0f} s)",
            flush=True,
        )
    acc = np.array([r["accuracy"] for r in rows])
    inst = np.array([r["accuracy_instances"] for r in rows])
    bad = [r for r in rows if r["accuracy_instances"] >= 0.95 and r["accuracy"] < 0.90]
    mean = {k: float(np.mean([r[k] for r in rows])) for k in ("TSA", "TLA", "TIR", "score")}
    lines = [
        "# End to end: U-Net segmentation + learned FDI numbering",
        "",
        "Rerun: `OMP_NUM_THREADS=1 .venv/bin/python "
        f"benchmarks/bench_fdi_e2e.py{' --shipped' if args.shipped else ''}` "
        f"({len(rows)} scans, {time.time() - t0:.0f} s).",
        "",
        "**The segmentation is in-sample**: no held-out U-Net fold models exist, so the "
        "shipped U-Net",
        "(trained on all 120 scans) segments every scan. "
        + (
            "The numbering is the shipped classifier (in-sample too)."
            if args.shipped
            else "The FDI classifier is held out: each scan is numbered by the fold model "
            "that never saw its patient."
        ),
        "",
        "| measure | value | bar (issue 12) |",
        "|---|---|---|",
        f"| Eq. 14 with our FDI numbers, mean | {acc.mean() * 100:.2f} % (worst "
        f"{acc.min() * 100:.2f} %) | >= 98.0 % |",
        f"| Eq. 14 teeth matched to the truth, mean | {inst.mean() * 100:.2f} % | |",
        f"| scans with matched >= 95 % but FDI < 90 % | {len(bad)} "
        f"({', '.join(r['name'] for r in bad) or '-'}) | 0 |",
        f"| official TSA / TLA (exp(-d)) / TIR | {mean['TSA']:.4f} / {mean['TLA']:.4f} "
        f"/ {mean['TIR']:.4f} | TIR >= 0.975 |",
        f"| official score (mean of the three) | {mean['score']:.4f} | >= 0.975 |",
        "",
        "| scan | fold | Eq. 14 | matched | TIR | numbering_confidence |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        if r["accuracy"] < 0.97 or r["TIR"] < 0.95:
            lines.append(
                f"| {r['name']} | {r['fold']} | {r['accuracy'] * 100:.1f} % | "
                f"{r['accuracy_instances'] * 100:.1f} % | "
                f"{r['TIR']:.3f} | {r['numbering_confidence']:.3f} |"
            )
    Path(args.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines[:16]))


if __name__ == "__main__":
    main()
