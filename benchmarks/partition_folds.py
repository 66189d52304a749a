"""Per patient fold figures of a ``bench_partition.py --json`` run (issue 17).

    .venv/bin/python benchmarks/partition_folds.py ROWS.json [--key real]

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
    a = ap.parse_args()
    rows = json.loads(a.rows.read_text())[a.key]
    fold = patient_folds([r["scan"].split("_")[0] for r in rows], 5, 0)
    iou = np.array([r["iou"] for r in rows])
    acc = np.array([r["acc"] for r in rows])
    dcd = np.array([r.get("dcd", np.nan) for r in rows])
    print("| fold | teeth | gross (IoU < 0.8) | area acc mean | DCD mean |")
    print("|---|---|---|---|---|")
    for k in [*range(5), None]:
        m = np.ones(len(rows), bool) if k is None else fold == k
        print(f"| {'all' if k is None else k} | {m.sum()} | {(iou[m] < 0.8).sum()} ({100 * (iou[m] < 0.8).mean():.2f} %) "
              f"| {100 * acc[m].mean():.2f} % | {np.nanmean(dcd[m]):.3f} mm |")
    pos = np.array([r["tooth"] % 10 for r in rows])
    print("gross by position 1..8:", [int(((iou < 0.8) & (pos == p)).sum()) for p in range(1, 9)])


if __name__ == "__main__":
    main()
