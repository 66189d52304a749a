"""Per patient fold figures of a ``bench_partition.py --json`` run (issue 17).

    .venv/bin/python benchmarks/partition_folds.py ROWS.json [--key real] [--two]

Prints, for each of the 5 patient folds (:func:`toothseg.training.cv.patient_folds`,
seed 0, the folds the check limits are fitted on), the teeth, the gross misses (face
IoU < 0.8), the mean area accuracy and the mean DCD, and the same by tooth position.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main() -> None:
    from toothseg.training.cv import patient_folds

    ap = argparse.ArgumentParser()
    ap.add_argument("rows", type=Path)
    ap.add_argument("--key", default="real")
    ap.add_argument("--two", action="store_true", help="a --third-click run: the two-click answers")
    a = ap.parse_args()
    rows = json.loads(a.rows.read_text())[a.key]
    if a.two:
        rows = [{**r, **r["two"]} if "two" in r else r for r in rows]
    fold = patient_folds([r["scan"].split("_")[0] for r in rows], 5, 0)
    iou = np.array([r["iou"] for r in rows])
    acc = np.array([r["acc"] for r in rows])
    dcd = np.array([r.get("dcd", np.nan) for r in rows])
    print("| fold | teeth | gross (IoU < 0.8) | area acc mean | DCD mean |")
    print("|---|---|---|---|---|")
    for k in [*range(5), None]:
        m = np.ones(len(rows), bool) if k is None else fold == k
        print(
            f"| {'all' if k is None else k} | {m.sum()} | {(iou[m] < 0.8).sum()} "
            f"({100 * (iou[m] < 0.8).mean():.2f} %) "
            f"| {100 * acc[m].mean():.2f} % | {np.nanmean(dcd[m]):.3f} mm |"
        )
    pos = np.array([r["tooth"] % 10 for r in rows])
    print("gross by position 1..8:", [int(((iou < 0.8) & (pos == p)).sum()) for p in range(1, 9)])
    cpu = np.array([r["cpu_ms"] for r in rows if "cpu_ms" in r])
    if cpu.size:
        print(
            f"CPU ms per click: p50 {np.percentile(cpu, 50):.1f} p95 {np.percentile(cpu, 95):.1f}; "
            f"flagged (confidence <= 0.5) {sum(r.get('confidence', 1.0) <= 0.5 for r in rows)}; "
            f"scans {len({r['scan'] for r in rows})}"
        )


if __name__ == "__main__":
    main()
