"""FDI numbering of the *true* teeth: how much of the Eq. 14 error is numbering alone.

Each scan's ground-truth teeth are given to :func:`toothseg.auto.fdi.assign_fdi` as
instances (the segmentation is then perfect), and the codes it returns are compared
with the annotators' codes. Accuracy is Eq. 14 (area-weighted faces) with our codes.
Since issue 12 the numbering is the learned classifier, whose shipped model was trained on
these same 120 scans: this benchmark is in-sample. The held-out (patient-fold) numbers
are in ``benchmarks/bench_fdi.py`` / ``benchmarks/results/fdi.md``.

    .venv/bin/python benchmarks/bench_fdi_oracle.py [--limit 120] [--out FILE]

Writes benchmarks/results/fdi_oracle.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "iosseg-train"


def number_truth(
    vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray, face_labels: np.ndarray
) -> dict:
    """Our codes for the true teeth of one scan, and the Eq. 14 accuracy they give."""
    from toothseg.auto.fdi import assign_fdi_details
    from toothseg.eval.metrics import area_accuracy

    ids = np.unique(labels[labels > 0])
    inst = np.where(labels > 0, np.searchsorted(ids, labels) + 1, 0)
    d = assign_fdi_details(vertices, faces, inst)
    ours = {int(ids[i - 1]): int(c) for i, c in d.fdi.items()}  # true code -> our code
    lut = np.zeros(
        max(int(face_labels.max()), int(ids.max())) + 1, np.int64
    )  # true code -> our code, 0 = gum
    for t, c in ours.items():
        lut[t] = c
    acc = area_accuracy(
        vertices, faces, face_labels, lut[face_labels], true_on="faces", pred_on="faces"
    )
    widths = {int(ids[i - 1]): float(hi - lo) for i, (lo, hi) in d.arc.items()}
    return {
        "jaw": d.jaw,
        "ours": ours,
        "truth": [int(t) for t in ids],
        "accuracy": acc,
        "widths": widths,
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=str(DATA))
    ap.add_argument("--limit", type=int, default=120)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "fdi_oracle.md"))
    args = ap.parse_args()
    from toothseg.training.dataset import list_scans, load_scan_mesh, read_labels

    rows = []
    for rec in list_scans(Path(args.data))[: args.limit]:
        mesh = load_scan_mesh(rec.mesh_path)
        v, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
        lab = read_labels(rec.label_path, len(v), len(f))
        r = number_truth(v, f, np.asarray(lab["labels"]), np.asarray(lab["face_labels"]))
        r["name"] = rec.name
        rows.append(r)
        wrong = sum(r["ours"].get(t) != t for t in r["truth"])
        print(f"{rec.name} acc={r['accuracy']:.4f} wrong={wrong}/{len(r['truth'])}", flush=True)

    n_teeth = sum(len(r["truth"]) for r in rows)
    n_ok = sum(r["ours"].get(t) == t for r in rows for t in r["truth"])
    acc = np.array([r["accuracy"] for r in rows])
    n_jaw_ok = sum(r["jaw"] == ("upper" if r["name"].endswith("_U") else "lower") for r in rows)
    lines = [
        "# FDI numbering of the true teeth (segmentation perfect, numbering ours)",
        "",
        "Rerun: `.venv/bin/python benchmarks/bench_fdi_oracle.py`. The true teeth of each scan are",
        "numbered by `toothseg.auto.fdi.assign_fdi` (jaw detected, not given) and "
        "compared with the",
        "annotation. This isolates the numbering from the model and the refinement.",
        "",
        f"- scans: {len(rows)}; teeth numbered as annotated: {n_ok}/{n_teeth} "
        f"({n_ok / n_teeth * 100:.1f} %)",
        f"- Eq. 14 accuracy with our codes: mean {acc.mean() * 100:.2f} %, worst "
        f"{acc.min() * 100:.2f} %; scans < 93 %: {int((acc < 0.93).sum())}",
        f"- jaw detected correctly: {n_jaw_ok}/{len(rows)}",
        "",
        "Every scan where a code differs. Teeth are listed in the annotators' order with their",
        "mesio-distal width along our arch (mm); `annotated → ours`.",
        "",
        "| scan | Eq. 14 | differing teeth (annotated → ours, width mm) |",
        "|---|---|---|",
    ]
    for r in rows:
        diff = [
            f"{t}→{r['ours'].get(t, 0) or '–'} ({r['widths'][t]:.1f})"
            for t in r["truth"]
            if r["ours"].get(t) != t
        ]
        if diff:
            lines.append(f"| {r['name']} | {r['accuracy'] * 100:.1f} % | {', '.join(diff)} |")
    lines.append("")
    Path(args.out).write_text("\n".join(lines))
    print(f"{n_ok}/{n_teeth} teeth, mean {acc.mean():.4f}, scans<93%: {int((acc < 0.93).sum())}")


if __name__ == "__main__":
    main()
