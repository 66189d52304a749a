"""Interactive partition (issues 5, 17): accuracy with simulated clicks, and speed per click pair.

The simulated user clicks the two interproximal gaps of every tooth (from ground
truth, :func:`toothseg.eval.click_simulation.simulated_clicks`).  Per tooth:

* accuracy: area-weighted fraction of correctly classified faces (tooth / not
  tooth) among the faces within 1.5 tooth radii of the true tooth's centroid;
* IoU of the tooth's faces; DCD (mm) of that tooth's cut (binary labelling);
* elapsed time of the click pair (p50 / p95), wall clock (``ms``) and the thread's CPU
  time (``cpu_ms``: what the click costs on a quiet core; the partition is single
  threaded, so on a busy machine the wall clock mostly measures the wait for a core).

With ``--third-click`` a simulated user looks at every tooth whose IoU is under 0.9
and adds one click where the answer is most wrong: inside the tooth at the deepest
point of the largest missed part, or outside it at the deepest point of what was
wrongly taken (:func:`third_click`); the tooth is then partitioned again with it.
``--resolution N`` takes N scans as released (16k faces) and Loop-subdivided to 256k
faces with 10 µm of noise (:func:`toothseg.eval.variants.make_variant`) and compares the
mean IoU of the same teeth.

Per scan the partitions are merged into one labelling (each tooth its true FDI
number, in click order, later teeth not overwriting earlier ones) and scored with
Eq. 14 and DCD, the automatic pipeline's figures.

    .venv/bin/python benchmarks/bench_partition.py [--limit 20] [--synthetic 2] [--faces 200000]
        [--literal-weights] [--no-snap] [--refine-lingual] [--no-checks] [--third-click]
        [--resolution 0] [--json ROWS.json] [--out benchmarks/results/partition.md]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "iosseg-train"


def third_click(v, labels_true, pred, tooth):
    """The simulated user's third click: ``("inside" | "outside", (3,) point)``.

    Where the answer is most wrong, by area proxy (vertex count): the missed part of the
    tooth (click inside it) or the part wrongly taken (click outside); at its deepest
    vertex, the one furthest from the rest of the mesh.
    """
    from scipy.spatial import cKDTree

    tv = labels_true == tooth
    miss, extra = tv & ~pred, pred & ~tv
    kind, region = ("inside", miss) if miss.sum() >= extra.sum() else ("outside", extra)
    ids = np.flatnonzero(region)
    rest = np.flatnonzero(~region)
    d, _ = cKDTree(v[rest]).query(v[ids])
    return kind, v[ids[int(np.argmax(d))]]


def _tooth_scores(v, f, labels, tf, pf, area, cent, tooth):
    """``{"acc", "iou", "dcd"}`` of one tooth's answer ``pf`` (faces) against the truth ``tf``."""
    from toothseg.eval.boundary import dcd

    tv = labels == tooth
    c = v[tv].mean(axis=0)
    rad = float(np.linalg.norm(v[tv] - c, axis=1).max())
    loc = np.linalg.norm(cent - c, axis=1) < 1.5 * rad
    acc = 1.0 - float(area[loc & (pf != tf)].sum() / area[loc].sum())
    iou = float(area[pf & tf].sum() / max(area[pf | tf].sum(), 1e-12))
    d = dcd(v, f, tf.astype(int), pf.astype(int), true_on="faces", pred_on="faces")
    return {"acc": acc, "iou": iou, "dcd": float(d)}


def score_scan(name, mesh, labels, face_labels, params, refine, model=None, third=False):
    from toothseg.eval.boundary import dcd
    from toothseg.eval.click_simulation import simulated_clicks
    from toothseg.eval.metrics import area_accuracy
    from toothseg.geometry.topology import face_areas
    from toothseg.interactive.partition import partition_tooth, prepare_partition

    v, f = mesh.vertices, mesh.faces
    auto = None
    if model is not None:
        from toothseg.auto.pipeline import segment

        auto = segment(mesh, model=model).labels
    t0 = time.perf_counter()
    ctx = prepare_partition(mesh, auto_labels=auto)
    ctx.warm(params.f_s, params.f_l, params.lam)
    prep_ms = (time.perf_counter() - t0) * 1e3
    area = face_areas(v, f)
    cent = v[f].mean(axis=1)
    merged = np.zeros(len(v), np.int32)
    rows = []
    for tooth in sorted(set(labels[labels > 0].tolist())):
        pts = simulated_clicks(v, f, labels, tooth)
        if pts is None:
            continue
        tf = face_labels == tooth
        c0 = time.thread_time()
        try:
            p = partition_tooth(ctx, pts, refine_lingual=refine, params=params)
        except ValueError as exc:
            rows.append(
                {"scan": name, "tooth": tooth, "error": str(exc)[:120], "acc": 0.0, "iou": 0.0}
            )
            continue
        pv = np.zeros(len(v), bool)
        pv[p.vertices] = True
        pf = pv[f].sum(axis=1) >= 2
        cpu_ms = (time.thread_time() - c0) * 1e3
        first_iou = float(area[pf & tf].sum() / max(area[pf | tf].sum(), 1e-12))
        extra_click = None
        two = None
        if third and pf.any():  # the two-click answer, scored as well (one run gives both tables)
            two = {
                **_tooth_scores(v, f, labels, tf, pf, area, cent, tooth),
                "ms": p.elapsed_ms,
                "cpu_ms": cpu_ms,
                "confidence": p.confidence,
                "failed_checks": p.checks_failed,
            }
        if third and first_iou < 0.9:
            kind, q = third_click(v, labels, pv, tooth)
            try:
                c0 = time.thread_time()
                p = partition_tooth(ctx, pts, refine_lingual=refine, params=params, **{kind: q})
                cpu_ms = (time.thread_time() - c0) * 1e3
                extra_click = kind
            except ValueError:
                pass
            pv = np.zeros(len(v), bool)
            pv[p.vertices] = True
            pf = pv[f].sum(axis=1) >= 2
        if not pf.any():
            rows.append(
                {"scan": name, "tooth": tooth, "error": "empty tooth", "acc": 0.0, "iou": 0.0}
            )
            continue
        free = pv & (merged == 0)
        merged[free] = tooth
        rows.append(
            {
                "scan": name,
                "tooth": tooth,
                **_tooth_scores(v, f, labels, tf, pf, area, cent, tooth),
                "ms": p.elapsed_ms,
                "cpu_ms": cpu_ms,
                "fdi_ok": p.fdi == tooth,
                "confidence": p.confidence,
                "failed_checks": p.checks_failed,
                "first_iou": first_iou,
                "third": extra_click,
                **({"two": two} if two is not None else {}),
            }
        )
    jaw_acc = area_accuracy(v, f, face_labels, merged, true_on="faces", pred_on="vertices")
    jaw_dcd = dcd(v, f, face_labels, merged, true_on="faces", pred_on="vertices")
    return rows, {"scan": name, "eq14": jaw_acc, "dcd": float(jaw_dcd), "prep_ms": prep_ms}


def summarise(rows, jaws):
    ok = [r for r in rows if "error" not in r]
    ms = np.array([r["ms"] for r in ok]) if ok else np.zeros(1)
    cpu = np.array([r.get("cpu_ms", np.nan) for r in ok]) if ok else np.zeros(1)
    acc = np.array([r["acc"] for r in rows])
    return {
        "teeth": len(rows),
        "failed": len(rows) - len(ok),
        "acc_mean": float(acc.mean()) if len(acc) else 0.0,
        "acc_median": float(np.median(acc)) if len(acc) else 0.0,
        "acc_ge_97": float((acc >= 0.97).mean()) if len(acc) else 0.0,
        "iou_mean": float(np.mean([r["iou"] for r in rows])) if rows else 0.0,
        "dcd_mean": float(np.mean([r["dcd"] for r in ok])) if ok else float("nan"),
        "dcd_median": float(np.median([r["dcd"] for r in ok])) if ok else float("nan"),
        "ms_p50": float(np.percentile(ms, 50)),
        "ms_p95": float(np.percentile(ms, 95)),
        "cpu_ms_p50": float(np.percentile(cpu, 50)),
        "cpu_ms_p95": float(np.percentile(cpu, 95)),
        "jaw_eq14": float(np.mean([j["eq14"] for j in jaws])) if jaws else 0.0,
        "jaw_dcd": float(np.mean([j["dcd"] for j in jaws])) if jaws else 0.0,
        "prep_ms": float(np.mean([j["prep_ms"] for j in jaws])) if jaws else 0.0,
        "fdi_correct": float(np.mean([r["fdi_ok"] for r in ok])) if ok else 0.0,
        "gross_lt_0.8": int(sum(r["iou"] < 0.8 for r in rows)),
        "gross_pct": float(100.0 * np.mean([r["iou"] < 0.8 for r in rows])) if rows else 0.0,
        "flagged": int(sum(r.get("confidence", 1.0) <= 0.5 for r in ok)),
        "gross_unflagged": int(sum(r["iou"] < 0.8 and r.get("confidence", 1.0) > 0.5 for r in ok)),
        "third_clicks": int(sum(r.get("third") is not None for r in ok)),
    }


def main() -> None:
    from toothseg.eval.synthetic import make_jaw
    from toothseg.interactive.partition import PartitionParams
    from toothseg.io.mesh_io import load_mesh

    ap = argparse.ArgumentParser()
    ap.add_argument("--limit", type=int, default=20)
    ap.add_argument("--synthetic", type=int, default=2)
    ap.add_argument("--faces", type=int, default=200000)
    ap.add_argument(
        "--offset", type=int, default=0, help="shift the scan selection by this many patients"
    )
    ap.add_argument(
        "--literal-weights", action="store_true", help="f_S=1 on concave edges, f_L=0.001 elsewhere"
    )
    ap.add_argument("--no-snap", action="store_true")
    ap.add_argument("--refine-lingual", action="store_true")
    ap.add_argument(
        "--no-checks",
        action="store_true",
        help="return the best voted candidate unchecked (issue 5)",
    )
    ap.add_argument(
        "--third-click", action="store_true", help="a third click on teeth under IoU 0.9"
    )
    ap.add_argument(
        "--resolution",
        type=int,
        default=0,
        metavar="N",
        help="also N scans at 16k and at 256k faces + 10 um noise: mean IoU of the same teeth",
    )
    ap.add_argument("--json", type=Path, default=None, help="write the per-tooth rows as JSON")
    ap.add_argument(
        "--auto",
        action="store_true",
        help="run the shipped model first, for the suggested FDI numbers (in-sample on these "
        "scans)",
    )
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="override a PartitionParams field (float), e.g. --set lam=0.01",
    )
    a = ap.parse_args()
    prm = PartitionParams(snap=not a.no_snap, checks=not a.no_checks)
    if a.literal_weights:
        prm = PartitionParams(f_s=1.0, f_l=0.001, snap=not a.no_snap, checks=not a.no_checks)
    import dataclasses

    over = {kv.split("=")[0]: float(kv.split("=")[1]) for kv in a.set}
    if over:
        prm = dataclasses.replace(prm, **over)
    model = None
    if a.auto:
        from toothseg.auto.pipeline import load_model

        model = load_model()
    out = {}
    if DATA.is_dir() and a.limit > 0:
        names = sorted(p.stem for p in DATA.glob("*.ply"))
        if a.limit < len(names):
            # every step-th patient, alternating lower and upper jaws (names sort L, U)
            step = max(1, len(names) // a.limit)
            names = list(
                dict.fromkeys(
                    names[min(k * step + (k % 2) + 2 * a.offset, len(names) - 1)]
                    for k in range(a.limit)
                )
            )
        rows, jaws = [], []
        for nm in names:
            truth = json.loads((DATA / f"{nm}.json").read_text())
            mesh = load_mesh(DATA / f"{nm}.ply")
            r, j = score_scan(
                nm,
                mesh,
                np.asarray(truth["labels"]),
                np.asarray(truth["face_labels"]),
                prm,
                a.refine_lingual,
                model,
                third=a.third_click,
            )
            rows += r
            jaws.append(j)
            print(nm, f"eq14 {j['eq14']:.4f} dcd {j['dcd']:.3f}", flush=True)
            if a.json:  # as it goes, so that a stopped run leaves its rows
                a.json.write_text(json.dumps({"real": rows, "jaws": jaws}))
        if a.third_click:  # the same teeth with two clicks only (jaw figures: with the third click)
            two = [{**r, **r["two"], "third": None} if "two" in r else r for r in rows]
            out["real_two_clicks"] = (summarise(two, jaws), names, two)
        out["real"] = (summarise(rows, jaws), names, rows)
    srows, sjaws = [], []
    for k in range(a.synthetic):
        jaw = make_jaw("lower" if k % 2 == 0 else "upper", n_faces=a.faces, seed=11 + k)
        r, j = score_scan(
            f"synthetic-{k}",
            jaw.mesh,
            jaw.labels,
            jaw.face_labels,
            prm,
            a.refine_lingual,
            model,
            third=a.third_click,
        )
        srows += r
        sjaws.append(j)
        print(j["scan"], f"eq14 {j['eq14']:.4f} dcd {j['dcd']:.3f}", flush=True)
    if a.synthetic:
        out["synthetic"] = (summarise(srows, sjaws), [j["scan"] for j in sjaws], srows)
    if a.resolution and DATA.is_dir():
        out.update(resolution_part(a.resolution, prm))
    if a.json:
        a.json.write_text(json.dumps({k: rows for k, (_s, _n, rows) in out.items()}))
    for key, (s, _names, _) in out.items():
        print(
            key, json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in s.items()})
        )
    if a.out:
        lines = [
            f"# Interactive partition, simulated clicks ({time.strftime('%Y-%m-%d')})",
            "",
            "Command: `.venv/bin/python benchmarks/bench_partition.py --limit "
            f"{a.limit} --offset {a.offset} --synthetic {a.synthetic} --faces {a.faces}"
            + (" --literal-weights" if a.literal_weights else "")
            + (" --no-snap" if a.no_snap else "")
            + (" --refine-lingual" if a.refine_lingual else "")
            + (" --no-checks" if a.no_checks else "")
            + (" --third-click" if a.third_click else "")
            + (f" --resolution {a.resolution}" if a.resolution else "")
            + "".join(f" --set {kv}" for kv in a.set)
            + (" --auto" if a.auto else "")
            + "`",
            f"Parameters: {prm}",
            "",
        ]
        for key, (s, names, rows) in out.items():
            lines += [f"## {key}: {len(names)} scans", "", "| metric | value |", "|---|---|"]
            lines += [
                f"| {k} | {v:.4f} |" if isinstance(v, float) else f"| {k} | {v} |"
                for k, v in s.items()
            ]
            worst = sorted(rows, key=lambda r: r["acc"])[:8]
            lines += [
                "",
                "Worst teeth: "
                + ", ".join(f"{r['scan']}/{r['tooth']} {r['acc']:.3f}" for r in worst),
                "",
            ]
        a.out.write_text("\n".join(lines) + "\n")


def resolution_part(n, prm):
    """The same teeth on N scans at 16k faces and Loop-subdivided to 256k faces, 10 µm noise."""
    from toothseg.eval.variants import make_variant
    from toothseg.geometry.labels import vertex_labels_from_face_labels
    from toothseg.io.mesh_io import load_mesh
    from toothseg.types import Mesh

    names = sorted(p.stem for p in DATA.glob("*.ply"))
    step = max(1, len(names) // n)
    names = [names[min(k * step + (k % 2), len(names) - 1)] for k in range(n)]
    res = {}
    for tag in ("16k", "256k_10um"):
        rows, jaws = [], []
        for nm in names:
            truth = json.loads((DATA / f"{nm}.json").read_text())
            mesh = load_mesh(DATA / f"{nm}.ply")
            fl = np.asarray(truth["face_labels"])
            if tag == "16k":
                r, j = score_scan(nm, mesh, np.asarray(truth["labels"]), fl, prm, False)
            else:
                var = make_variant(
                    mesh.vertices, mesh.faces, fl, 256000, method="loop", sigma_um=10.0, seed=1
                )
                lab = vertex_labels_from_face_labels(var.faces, var.face_labels, len(var.vertices))
                r, j = score_scan(
                    nm, Mesh(var.vertices, var.faces), lab, var.face_labels, prm, False
                )
            rows += r
            jaws.append(j)
            print(tag, nm, f"mean IoU {np.mean([x['iou'] for x in r]):.4f}", flush=True)
        res[f"resolution_{tag}"] = (summarise(rows, jaws), names, rows)
    return res


if __name__ == "__main__":
    main()
