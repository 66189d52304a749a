"""Issue 14 bars: CT teeth registered to an intraoral scan, crowns fused with roots.

Rerun: ``OMP_NUM_THREADS=2 nice -n 10 .venv/bin/python benchmarks/bench_reconstruct.py``
(writes ``benchmarks/results/reconstruct_raw.json``; phantom pairs are cached in
``/tmp/toothseg_bench_reconstruct``). ``--poses N`` (default 20), ``--quick`` (one quadrant),
``--jaw``, ``--seed``, ``--optical-res-mm`` (another full pair; default upper, 5, 0.15).

Parts:

1. registration from ``--poses`` random starting poses (uniform rotation, +-50 mm, +-5 %
   scale, on top of the pair's own pose), no landmarks: RMS over the CT tooth surfaces,
   rotation and scale error, inlier fraction, success;
2. the whole pipeline (CT included) on the first pose: per-tooth Dice against the true
   whole tooth, closed / manifold / crossings, crown vertex deviation, root length error,
   time;
3. bad input: a CT without teeth, a scan of the other jaw, a scan of another patient.
"""

from __future__ import annotations

import argparse
import json
import pickle
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from toothseg.ct.complete import complete_teeth, crown_points  # noqa: E402
from toothseg.ct.optical_phantom import make_pair, random_similarity  # noqa: E402
from toothseg.ct.pipeline import reconstruct  # noqa: E402
from toothseg.ct.recon_eval import registration_errors, score_complete  # noqa: E402
from toothseg.ct.register import register  # noqa: E402
from toothseg.errors import ToothSegError  # noqa: E402
from toothseg.geometry.topology import vertex_normals  # noqa: E402
from toothseg.io.volume import Volume  # noqa: E402

CACHE = Path("/tmp/toothseg_bench_reconstruct")


def cached(name: str, build):
    CACHE.mkdir(exist_ok=True)
    f = CACHE / f"{name}.pkl"
    if f.exists():
        return pickle.loads(f.read_bytes())
    t = time.perf_counter()
    obj = build()
    print(f"built {name} in {time.perf_counter() - t:.0f} s", flush=True)
    f.write_bytes(pickle.dumps(obj))
    return obj


def transformed(pair, m):
    v = pair.vertices @ m[:3, :3].T + m[:3, 3]
    return v, m @ pair.matrix


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--poses", type=int, default=20)
    ap.add_argument("--quick", action="store_true", help="one upper quadrant at 0.5 mm")
    ap.add_argument("--jaw", default="upper", help="the scanned jaw of the full pair")
    ap.add_argument("--seed", type=int, default=5, help="phantom patient of the full pair")
    ap.add_argument(
        "--optical-res-mm", type=float, default=0.15, help="scan grid of the full pair (mm)"
    )
    ap.add_argument(
        "--parts", default="pipeline,poses,bad", help="comma list of pipeline, poses, bad"
    )
    ap.add_argument(
        "--out", default=None, help="default benchmarks/results/reconstruct_raw[_PARTS].json"
    )
    args = ap.parse_args()
    spec: dict[str, Any]
    if args.quick:
        spec = dict(
            jaw="upper",
            ct_jaws=("upper",),
            quadrants=(1,),
            spacing=(0.5,) * 3,
            supersample=1,
            seed=1,
            pose_seed=3,
            optical_res_mm=0.2,
        )
        name = "quick"
    else:
        # both jaws in the CT, mouth closed, 0.4 mm; the scan of the upper jaw at 0.15 mm
        spec = dict(
            jaw=args.jaw,
            ct_jaws=("upper", "lower"),
            spacing=(0.4, 0.4, 0.4),
            seed=args.seed,
            pose_seed=1 if args.seed == 5 else args.seed + 1,
            optical_res_mm=args.optical_res_mm,
            fillings=(16,),
            missing=(18, 28, 38, 48),
        )
        name = "full"
        if (args.jaw, args.seed, args.optical_res_mm) != ("upper", 5, 0.15):
            name = f"full_{args.jaw}_{args.seed}_{args.optical_res_mm}"
    pair = cached(name, lambda: make_pair(**spec))
    report: dict[str, Any] = {
        "spec": {k: (list(v) if isinstance(v, tuple) else v) for k, v in spec.items()},
        "optical_vertices": int(len(pair.vertices)),
        "optical_faces": int(len(pair.faces)),
        "ct_shape": list(pair.ct.volume.shape),
    }
    print(report, flush=True)

    parts = set(args.parts.split(","))
    out = args.out or str(
        ROOT
        / "benchmarks/results"
        / (
            "reconstruct_raw.json"
            if parts == {"pipeline", "poses", "bad"}
            else f"reconstruct_raw_{'_'.join(sorted(parts))}.json"
        )
    )
    # --- 2. whole pipeline, first pose, CT included (timed) ---
    rng = np.random.default_rng(2026)
    poses = [random_similarity(rng, pair.vertices.mean(0)) for _ in range(args.poses)]
    v0, m0 = transformed(pair, poses[0])
    if "pipeline" in parts:
        _pipeline(report, pair, v0, m0)
    ct = cached(f"{name}_ct", lambda: reconstruct(pair.ct.volume))
    jaw_teeth = [x for x in ct.teeth if (x.fdi // 10 in (1, 2)) == (pair.jaw == "upper")]
    allv = np.concatenate([x.vertices for x in jaw_teeth])
    if "poses" in parts:
        _poses(report, pair, poses, jaw_teeth, allv)
    if "bad" in parts:
        _bad(report, pair, v0)
    Path(out).write_text(json.dumps(report, indent=1, default=float))
    return 0


def _pipeline(report: dict[str, Any], pair: Any, v0: np.ndarray, m0: np.ndarray) -> None:
    t = time.perf_counter()
    res = complete_teeth(pair.ct.volume, (v0, pair.faces), jaw=None)
    wall = time.perf_counter() - t
    sc = score_complete(res, pair, m0, v0)
    ct = res.ct
    assert ct is not None
    jaw_teeth = [x for x in ct.teeth if (x.fdi // 10 in (1, 2)) == (pair.jaw == "upper")]
    allv = np.concatenate([x.vertices for x in jaw_teeth])
    report["pipeline"] = {
        "wall_s": wall,
        "timings_ms": res.timings_ms,
        "jaw": res.jaw,
        "registration": res.registration.to_dict(),
        "registration_errors": registration_errors(res.registration.matrix, m0, allv),
        **{k: v for k, v in sc.items() if k != "per_tooth"},
        "per_tooth": {str(k): v for k, v in sc["per_tooth"].items()},
    }
    print(
        json.dumps({k: v for k, v in report["pipeline"].items() if k != "per_tooth"}, indent=1),
        flush=True,
    )


def _poses(
    report: dict[str, Any], pair: Any, poses: list, jaw_teeth: list, allv: np.ndarray
) -> None:
    """Registration from random poses (the CT result reused)."""
    src, src_n = crown_points(jaw_teeth)
    rows: list[dict[str, Any]] = []
    for i, pm in enumerate(poses):
        v, m_true = transformed(pair, pm)
        n = vertex_normals(v, pair.faces)
        t = time.perf_counter()
        row: dict[str, Any]
        try:
            reg = register(src, src_n, v, n, seed=i)
            err = registration_errors(reg.matrix, m_true, allv)
            row = {
                "pose": i,
                "ok": True,
                "s": time.perf_counter() - t,
                "fit_rms_mm": reg.rms_mm,
                "inliers": reg.inlier_fraction,
                **err,
            }
        except ToothSegError as exc:
            row = {"pose": i, "ok": False, "error": str(exc), "s": time.perf_counter() - t}
        row["pass"] = bool(
            row["ok"]
            and row["rms_mm"] <= 0.10
            and row["rotation_deg"] <= 0.3
            and row["scale_pct"] <= 0.3
        )
        rows.append(row)
        print(row, flush=True)
    report["poses"] = rows
    ok = [r for r in rows if r["ok"]]
    print(
        f"poses passed {sum(r['pass'] for r in rows)}/{len(rows)}; rms max "
        f"{max((r['rms_mm'] for r in ok), default=float('nan')):.3f} mm, rotation max "
        f"{max((r['rotation_deg'] for r in ok), default=float('nan')):.3f} deg, scale max "
        f"{max((r['scale_pct'] for r in ok), default=float('nan')):.3f} %"
    )


def _bad(report: dict[str, Any], pair: Any, v0: np.ndarray) -> None:
    """A CT without teeth, a scan of the other jaw, a scan of another patient."""
    bad: dict[str, Any] = {}
    rng_b = np.random.default_rng(7)
    empty = Volume(
        rng_b.normal(40.0, 30.0, (80, 80, 60)).astype(np.float32),
        np.diag([0.4, 0.4, 0.4, 1.0]),
        "array",
    )
    for label, run in (
        ("ct_without_teeth", lambda: complete_teeth(empty, (v0, pair.faces))),
        ("other_jaw", lambda: _other_jaw()),
        ("other_patient", lambda: _other_patient()),
    ):
        try:
            run()
            bad[label] = {"refused": False}
        except ToothSegError as exc:
            bad[label] = {"refused": True, "message": str(exc), "type": type(exc).__name__}
        print(label, bad[label], flush=True)
    report["bad_input"] = bad


def _small(seed: int, jaw: str, quadrant: int):
    return cached(
        f"small_{seed}_{jaw}_{quadrant}",
        lambda: make_pair(
            jaw=jaw,
            ct_jaws=(jaw,),
            quadrants=(quadrant,),
            spacing=(0.5,) * 3,
            supersample=1,
            seed=seed,
            pose_seed=seed,
            optical_res_mm=0.2,
        ),
    )


def _other_jaw():
    """CT of the upper right quadrant; the scan of a lower quadrant of the same patient."""
    up = _small(1, "upper", 1)
    low = _small(1, "lower", 4)
    ct = cached("small_1_upper_1_ct", lambda: reconstruct(up.ct.volume))
    return complete_teeth(ct, (low.vertices, low.faces))


def _other_patient():
    """CT of patient 1's upper right quadrant; the scan of patient 2's."""
    a = _small(1, "upper", 1)
    b = _small(2, "upper", 1)
    ct = cached("small_1_upper_1_ct", lambda: reconstruct(a.ct.volume))
    return complete_teeth(ct, (b.vertices, b.faces))


if __name__ == "__main__":
    raise SystemExit(main())
