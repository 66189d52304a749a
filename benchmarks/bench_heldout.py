"""End-to-end scores of the saved cross-validation fold models on their held-out patients.

`python -m toothseg.training.cv DATA --folds 5 ...` saves each fold's model as
``~/.cache/toothseg/cv/fold{k}.onnx``; this script reruns the whole pipeline
(repair, map, U-Net, refinement, FDI numbering) with those models on the scans of
the patients each fold never saw, so pipeline changes after training can be
re-scored without retraining.

    .venv/bin/python benchmarks/bench_heldout.py [--models ~/.cache/toothseg/cv] [--out FILE]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "iosseg-train"


def main() -> None:
    from toothseg.training.cv import (
        add_fold_model_arguments,
        end_to_end,
        patient_folds,
        saved_fold_models,
    )
    from toothseg.training.dataset import list_scans

    ap = argparse.ArgumentParser()
    add_fold_model_arguments(ap, str(DATA))
    ap.add_argument("--json", default=None, help="also write the per-scan rows as JSON")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "heldout.md"))
    args = ap.parse_args()
    recs = list_scans(Path(args.data))
    names = [r.name for r in recs]
    fold = patient_folds([n.split("_")[0] for n in names], args.folds, args.seed)
    lines = [
        "# Held-out end-to-end scores (patient-split CV fold models)",
        "",
        f"Rerun: `.venv/bin/python benchmarks/bench_heldout.py` (models from `{args.models}`).",
        "",
        "Accuracy is Eq. 14 with our FDI numbers; 'segmentation' is the same after matching each",
        "predicted tooth to its true tooth (what the model + refinement got right, "
        "whatever the numbering).",
        "",
        "| fold | scans | accuracy mean | median | worst | segmentation mean | worst | "
        "DCD mm mean | teeth found | FDI correct | scans < 93 % |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    allrows = []
    for k, model in saved_fold_models(args):
        val = [n for n, f in zip(names, fold, strict=True) if f == k]
        rows = end_to_end(model, Path(args.data), val)
        allrows += rows
        acc = np.array([r["accuracy"] for r in rows])
        seg = np.array([r["accuracy_instances"] for r in rows])
        dcd = np.array([r["dcd_mm"] for r in rows if np.isfinite(r["dcd_mm"])])
        found = np.mean([r["teeth_found_iou50"] for r in rows])
        fdi = np.mean([r["fdi_correct"] for r in rows])
        bad = ", ".join(
            f"{r['name']} {r['accuracy'] * 100:.1f}" for r in rows if r["accuracy"] < 0.93
        )
        lines.append(
            f"| {k} | {len(rows)} | {acc.mean() * 100:.2f} % | {np.median(acc) * 100:.2f} % | "
            f"{acc.min() * 100:.2f} % | {seg.mean() * 100:.2f} % | {seg.min() * 100:.2f} % | "
            f"{dcd.mean():.3f} | {found * 100:.1f} % | {fdi * 100:.1f} % | {bad or '-'} |"
        )
        for r in rows:
            print(
                f"fold {k} {r['name']} acc={r['accuracy']:.4f} dcd={r['dcd_mm']:.3f} "
                f"fdi={r['fdi_correct']:.2f}",
                flush=True,
            )
    if allrows:
        acc = np.array([r["accuracy"] for r in allrows])
        seg = np.array([r["accuracy_instances"] for r in allrows])
        dcd = np.array([r["dcd_mm"] for r in allrows if np.isfinite(r["dcd_mm"])])
        found = np.mean([r["teeth_found_iou50"] for r in allrows])
        fdi = np.mean([r["fdi_correct"] for r in allrows])
        lines.append(
            f"| all | {len(allrows)} | {acc.mean() * 100:.2f} % | {np.median(acc) * 100:.2f} % | "
            f"{acc.min() * 100:.2f} % | {seg.mean() * 100:.2f} % | {seg.min() * 100:.2f} % | "
            f"{dcd.mean():.3f} | {found * 100:.1f} % | {fdi * 100:.1f} % | |"
        )
    text = "\n".join(lines) + "\n"
    Path(args.out).write_text(text)
    if args.json:
        import json

        Path(args.json).write_text(json.dumps(allrows, indent=1))
    print(text)


if __name__ == "__main__":
    main()
