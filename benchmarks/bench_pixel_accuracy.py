"""Held-out pixel accuracy of the CV fold models at 128×512 and 256×1024, with and without flip TTA.

The training loop scores pixels at the training resolution (128×512) against masks
shrunk at that resolution. The shipped ONNX graph takes and returns 256×1024 (it
pools the input and upsamples the logits inside), which is the resolution of paper
000's images. This scores the ONNX output both ways on each fold's unseen patients:

- ``128×512``: the 256×1024 logits block-averaged 2×2, against the 128×512 targets
  (agrees with the training loop's number to ~0.02 pp);
- ``256×1024``: the logits as returned, against targets shrunk at 256×1024
  (2 px from the gum, 3 px from another tooth: the same millimetres);
- each also with ``flip_tta`` (`toothseg.auto.inference.OnnxSegmenter`).

Tooth vs background; pixels of hole-filling faces are ignored.

    .venv/bin/python benchmarks/bench_pixel_accuracy.py [--models ~/.cache/toothseg/cv] [--run 0]
        [--out FILE]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "iosseg-train"


def main() -> None:
    from toothseg.auto.inference import OnnxSegmenter
    from toothseg.training.cv import add_fold_model_arguments, patient_folds, saved_fold_models
    from toothseg.training.dataset import build_cache, list_scans
    from toothseg.training.dataset_targets import load_arrays
    from toothseg.training.pixel_metrics import pixel_accuracy

    ap = argparse.ArgumentParser()
    add_fold_model_arguments(ap, str(DATA))
    ap.add_argument("--out", default=None, help="append a markdown table here")
    args = ap.parse_args()
    # images cached by an older pipeline revision are fine for scoring a model trained on them;
    # build_cache returns one path per scan in list_scans order
    paths = build_cache(args.data, reuse_stale=True)
    fold = patient_folds([r.patient for r in list_scans(args.data)], args.folds, args.seed)
    rows = []
    for k, model in saved_fold_models(args):
        val = [p for p, f in zip(paths, fold, strict=True) if f == k]
        full, half = load_arrays(val, scale=1), load_arrays(val, scale=2)
        acc: dict[str, list[float]] = {"128": [], "256": [], "128 tta": [], "256 tta": []}
        for tta in (False, True):
            seg = OnnxSegmenter(model, threads=2, flip_tta=tta)
            tag = " tta" if tta else ""
            for i in range(len(val)):
                lg = seg.logits(full.image[i, 0])
                d = lg[1] - lg[0]
                acc["256" + tag].append(
                    pixel_accuracy(d > 0, full.targets[i, 0], full.targets[i, 2])
                )
                d2 = d.reshape(d.shape[0] // 2, 2, d.shape[1] // 2, 2).mean(axis=(1, 3))
                acc["128" + tag].append(
                    pixel_accuracy(d2 > 0, half.targets[i, 0], half.targets[i, 2])
                )
        row = {"fold": k, "scans": len(val), **{key: float(np.mean(v)) for key, v in acc.items()}}
        rows.append(row)
        print(json.dumps(row), flush=True)
    if not rows:
        raise SystemExit(f"no fold models in {args.models}")
    lines = [
        "",
        f"Models: `{args.models}`. Rerun: `.venv/bin/python "
        f"benchmarks/bench_pixel_accuracy.py --models {args.models}`",
        "",
        "| fold | scans | 128×512 | 128×512, flip TTA | 256×1024 | 256×1024, flip TTA |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['fold']} | {r['scans']} | {r['128'] * 100:.2f} % | {r['128 tta'] * 100:.2f} % | "
            f"{r['256'] * 100:.2f} % | {r['256 tta'] * 100:.2f} % |"
        )
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        with open(args.out, "a") as fh:
            fh.write(text)


if __name__ == "__main__":
    main()
