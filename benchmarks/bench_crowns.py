"""Issue 14 item 1: three ways to find the crowns on the optical scan, on the same pairs.

1. ``cosegment``: the registered CT teeth label the optical vertices
   (:func:`toothseg.ct.fusion.cosegment`, after Jung et al.);
2. ``bending``: paper 002's bending-function region growing (Eq. 6,
   :func:`toothseg.ct.bending.bending_segmentation`) seeded by the cores of (1);
3. ``unet``: our own optical segmentation pipeline (:func:`toothseg.segment`), which needs
   no CT.

Each is scored per vertex against the pair's truth (``PhantomPair.vertex_fdi``): the
fraction of vertices with the right FDI, crown-vs-gum agreement, and the per-tooth IoU
(mean and worst). The CT teeth are placed with the pair's true transform, so the scores
are those of the crown finding alone, not of the registration (0.05 mm RMS on these pairs,
``benchmarks/results/reconstruct.md``).

    OMP_NUM_THREADS=1 nice -n 10 .venv/bin/python benchmarks/bench_crowns.py [--quick]

Pairs are cached in ``/tmp/toothseg_bench_reconstruct`` (shared with bench_reconstruct.py;
the full pair takes minutes to build). Writes ``benchmarks/results/crowns.md``.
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

from toothseg.ct.bending import bending_segmentation  # noqa: E402
from toothseg.ct.fusion import cosegment  # noqa: E402
from toothseg.ct.optical_phantom import make_pair  # noqa: E402
from toothseg.ct.pipeline import reconstruct  # noqa: E402
from toothseg.geometry.topology import vertex_normals  # noqa: E402

sys.path.insert(0, str(ROOT / "benchmarks"))
from bench_reconstruct import cached  # noqa: E402

#: the pairs: the full pair of bench_reconstruct.py (its spec, verbatim) and two more
PAIRS: dict[str, dict[str, Any]] = {
    "full": dict(
        jaw="upper",
        ct_jaws=("upper", "lower"),
        spacing=(0.4, 0.4, 0.4),
        seed=5,
        pose_seed=1,
        optical_res_mm=0.15,
        fillings=(16,),
        missing=(18, 28, 38, 48),
    ),
    "lower_q34": dict(
        jaw="lower",
        ct_jaws=("lower",),
        quadrants=(3, 4),
        spacing=(0.3, 0.3, 0.3),
        seed=7,
        pose_seed=2,
        optical_res_mm=0.2,
        missing=(38, 46),
    ),
    "upper_q12_05": dict(
        jaw="upper",
        ct_jaws=("upper",),
        quadrants=(1, 2),
        spacing=(0.5, 0.5, 0.5),
        seed=9,
        pose_seed=4,
        optical_res_mm=0.12,
        noise_mm=0.01,
        missing=(15, 28),
    ),
}


def score(lab: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    lab = np.asarray(lab, np.int64)
    truth = np.asarray(truth, np.int64)
    ious = [
        float(((lab == c) & (truth == c)).sum() / max(((lab == c) | (truth == c)).sum(), 1))
        for c in np.unique(truth[truth > 0])
    ]
    return {
        "fdi_acc": float((lab == truth).mean()),
        "crown_gum": float(((lab > 0) == (truth > 0)).mean()),
        "iou_mean": float(np.mean(ious)),
        "iou_min": float(np.min(ious)),
    }


def run_pair(name: str, spec: dict[str, Any]) -> list[dict[str, Any]]:
    from toothseg.auto.pipeline import segment
    from toothseg.types import Mesh

    pair = cached(name, lambda: make_pair(**spec))
    ct = cached(f"{name}_ct", lambda: reconstruct(pair.ct.volume))
    m = pair.matrix
    upper = pair.jaw == "upper"
    teeth = []
    for t in ct.teeth:
        if (t.fdi // 10 in (1, 2)) == upper:
            v = t.vertices @ m[:3, :3].T + m[:3, 3]
            teeth.append((t.fdi, v, vertex_normals(v, t.faces)))
    ov, of = pair.vertices, pair.faces
    truth = pair.vertex_fdi
    rows = []
    t0 = time.perf_counter()
    co = cosegment(ov, teeth, vertex_normals(ov, of))
    t_co = time.perf_counter() - t0
    rows.append({"method": "cosegment", "s": t_co, **score(co, truth)})
    t0 = time.perf_counter()
    be = bending_segmentation(ov, of, co)
    rows.append({"method": "bending", "s": t_co + time.perf_counter() - t0, **score(be, truth)})
    t0 = time.perf_counter()
    seg = segment(Mesh(ov, of), jaw=pair.jaw)
    un = np.asarray(seg.labels)
    rows.append({"method": "unet", "s": time.perf_counter() - t0, **score(un, truth)})
    for r in rows:
        r.update(pair=name, vertices=len(ov), faces=len(of), teeth=len(teeth))
        print(r, flush=True)
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="the two smaller pairs only")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "crowns.md"))
    args = ap.parse_args()
    rows = []
    for name, spec in PAIRS.items():
        if args.quick and name == "full":
            continue
        rows += run_pair(name, spec)
    lines = [
        "# Crowns on the optical scan: co-segmentation, Eq. 6 region growing, U-Net (issue 14)",
        "",
        "Rerun: `OMP_NUM_THREADS=1 nice -n 10 .venv/bin/python benchmarks/bench_crowns.py` "
        "(see its docstring). Per-vertex scores against the phantom pair's truth; the CT "
        "teeth placed by the true transform.",
        "",
        "| pair | vertices / faces | method | FDI right | crown vs gum | tooth IoU mean | "
        "worst tooth IoU | s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['pair']} | {r['vertices']} / {r['faces']} | {r['method']} | "
            f"{100 * r['fdi_acc']:.2f} % | {100 * r['crown_gum']:.2f} % | {r['iou_mean']:.4f} | "
            f"{r['iou_min']:.4f} | {r['s']:.1f} |"
        )
    Path(args.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
