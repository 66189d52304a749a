"""Issue 14 on real anatomy: pairs built on the two real CBCT label maps (no per-tooth truth).

For each label map of ``../shared/data/ct-masks`` and each jaw it has, a CT phantom and an
optical scan of that jaw (:func:`toothseg.ct.label_pair.pair_from_label_map`: real tooth,
root and bone shapes; the scan's crowns above a gum sleeve, 0.2 mm grid, 20 µm noise, a
ragged border and holes), each in ``--poses`` random similarity poses (uniform rotation,
+-50 mm, +-5 % scale). Scored against the known transform and the jaw's voxel truth:

* registration: RMS over the CT tooth surfaces of the jaw (true vs estimated image), rotation
  and scale error, and whether the bars (0.10 mm, 0.3°, 0.3 %) hold;
* fusion: teeth fused, closed and manifold, with crossing faces; crown vertices moved (max);
* union Dice of the fused teeth (taken back by the true inverse transform, voxelised on the
  CT grid) against the jaw's tooth voxels; per-tooth Dice and root lengths have no truth
  here (the maps do not tell the teeth apart).

    OMP_NUM_THREADS=2 nice -n 10 .venv/bin/python benchmarks/bench_reconstruct_real.py

Writes ``benchmarks/results/reconstruct_real.md``; pairs and CT results are cached in
``/tmp/toothseg_bench_reconstruct`` (bench_reconstruct.cached).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from toothseg.ct.complete import complete_teeth  # noqa: E402
from toothseg.ct.label_pair import pair_from_label_map  # noqa: E402
from toothseg.ct.optical_phantom import random_similarity  # noqa: E402
from toothseg.ct.pipeline import reconstruct  # noqa: E402
from toothseg.ct.recon_eval import registration_errors, voxelize  # noqa: E402

sys.path.insert(0, str(ROOT / "benchmarks"))
from bench_ct import load_label_map  # noqa: E402
from bench_reconstruct import cached  # noqa: E402

MASKS = ROOT.parent / "shared" / "data" / "ct-masks"
MAPS = {
    "PostDentalSurgery": (
        "PostDentalSurgery_Segmentation.nii.gz",
        {1: "bone", 2: "bone", 3: "tooth", 4: "tooth", 5: "canal"},
        {3: "upper", 4: "lower"},
    ),
    "DBT1_0002": ("DBT1_0002.nii.gz", {1: "tooth"}, None),
}


def run(name: str, jaw: str, poses: int) -> list[dict[str, Any]]:
    fname, classes, jaw_labels = MAPS[name]
    lab, aff = load_label_map(MASKS / fname, classes)
    pair = cached(
        f"real_{name}_{jaw}",
        lambda: pair_from_label_map(lab, aff, classes, jaw=jaw, jaw_labels=jaw_labels),
    )
    t = time.perf_counter()
    ct = reconstruct(pair.ct.volume)
    ct_s = time.perf_counter() - t
    vol = pair.ct.volume
    truth = pair.ct.labels == 1
    rng = np.random.default_rng(7)
    rows = []
    for k in range(poses):
        mp = random_similarity(rng, pair.vertices.mean(0))
        v = pair.vertices @ mp[:3, :3].T + mp[:3, 3]
        m_true = mp @ pair.matrix
        t = time.perf_counter()
        try:
            res = complete_teeth(ct, (v, pair.faces), jaw=jaw)
        except Exception as exc:  # a failure is a result here
            rows.append({"map": name, "jaw": jaw, "pose": k, "error": str(exc)})
            print(rows[-1], flush=True)
            continue
        wall = time.perf_counter() - t + ct_s
        jaw_teeth = [x for x in ct.teeth if (x.fdi // 10 in (1, 2)) == (jaw == "upper")]
        allv = np.concatenate([x.vertices for x in jaw_teeth])
        err = registration_errors(res.registration.matrix, m_true, allv)
        inv = np.linalg.inv(m_true)
        pred = np.zeros(vol.shape, bool)
        dev = 0.0
        for tt in res.teeth:
            w = tt.vertices @ inv[:3, :3].T + inv[:3, 3]
            pred |= voxelize(w, tt.faces, vol.affine, vol.shape)
            if tt.n_crown:
                dev = max(dev, float(np.abs(tt.vertices[: tt.n_crown] - v[tt.crown_ids]).max()))
        dice = 2.0 * float((pred & truth).sum()) / max(float(pred.sum() + truth.sum()), 1.0)
        rows.append(
            {
                "map": name,
                "jaw": jaw,
                "pose": k,
                "faces": len(pair.faces),
                **err,
                "inliers": res.registration.inlier_fraction,
                "teeth": len(res.teeth),
                "fused": sum(t.fused for t in res.teeth),
                "closed": sum(t.watertight and t.manifold for t in res.teeth),
                "crossing": sum(t.self_intersections > 0 for t in res.teeth),
                "crown_dev_mm": dev,
                "union_dice": dice,
                "s": wall,
                "timings_ms": res.timings_ms,
            }
        )
        print({a: b for a, b in rows[-1].items() if a != "timings_ms"}, flush=True)
        ct_s = 0.0  # the CT is timed once, with the first pose
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--poses", type=int, default=3)
    ap.add_argument("--only", default=None, help="PostDentalSurgery or DBT1_0002")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "reconstruct_real.md"))
    args = ap.parse_args()
    if not MASKS.is_dir():
        print(f"skipped: {MASKS} is absent (needs ../shared beside the checkout)")
        return 0
    rows: list[dict[str, Any]] = []
    for name in MAPS:
        if args.only and name != args.only:
            continue
        for jaw in ("upper", "lower"):
            rows += run(name, jaw, args.poses)
    lines = [
        "# `toothseg reconstruct` on pairs built from the two real CBCT label maps",
        "",
        "Rerun: `OMP_NUM_THREADS=2 nice -n 10 .venv/bin/python "
        "benchmarks/bench_reconstruct_real.py` (see its docstring for what is scored).",
        "",
        "| map | jaw | pose | scan faces | RMS mm | rotation ° | scale % | inliers | teeth "
        "(fused / closed / crossing) | crown moved mm | union Dice | s (CT in the first) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['map']} | {r['jaw']} | {r['pose']} | failed: {r['error']} |")
            continue
        lines.append(
            f"| {r['map']} | {r['jaw']} | {r['pose']} | {r['faces']} | {r['rms_mm']:.3f} | "
            f"{r['rotation_deg']:.3f} | {r['scale_pct']:.3f} | {100 * r['inliers']:.1f} % | "
            f"{r['teeth']} ({r['fused']} / {r['closed']} / {r['crossing']}) | "
            f"{r['crown_dev_mm']:.4f} | {r['union_dice']:.3f} | {r['s']:.1f} |"
        )
    Path(args.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
