"""ORACLE experiment for the max-flow refinement (paper 000 §3.3 / §4.2).

For each real scan the ground-truth teeth are SHRUNK inward (the preliminary
regions the U-Net is trained to produce), refined with both capacity formulas,
and scored against the scan's ground-truth per-face labels (Eq. 14 accuracy, DCD).

Two ways to make the preliminary regions:

* ``--mode mesh`` (default): remove every tooth vertex within ``--shrink-mm``
  (geodesic, over same-label edges) of the tooth's boundary, directly on the mesh.
* ``--mode image``: the real pipeline path -- ``pipeline.prepare_scan`` (repair,
  trim, harmonic map, geometry image), ``inference.oracle_instances`` (the GT mask
  shrunk by ``--shrink-px`` pixels, island removal), ``backproject.image_to_vertices``;
  scored on the working mesh.

Run::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_refine.py            # 20 scans
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_refine.py --split tune --band-mm 2 3 4

Scans: the first 10 patients of the data folder, both jaws; patients 1-5
(007-011) are the tuning split, patients 6-10 (013-019) the report split.

Levels (``--level``):

* ``vertex``: :func:`toothseg.auto.refine.refine` on vertex labels, faces by the Eq. 14
  majority vote (paper 000);
* ``face``: :func:`toothseg.auto.refine.refine_faces`, the cut on the dual graph (faces);
  in image mode the preliminary faces come straight from the pixels
  (``image_to_faces``), in mesh mode from the Eq. 14 vote on the shrunk vertices;
* ``face-v``: ``face`` turned into vertex labels (Teeth3DS rule) and back into
  faces by Eq. 14 -- what a vertex-label consumer would see.

Image mode scores on the faces of the working mesh (repaired, trimmed), against
``pipeline.work_face_labels``; trimmed faces are not scored.  ``--synthetic N``
runs the mesh mode on ``synthetic.make_jaw("lower", n_faces=N, seed=1)`` instead.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_refine.py --split tune --level vertex face
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_refine.py --mode image --split report
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_refine.py --synthetic 200000
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from toothseg.auto.refine import refine_faces  # noqa: E402
from toothseg.eval.boundary import dcd  # noqa: E402
from toothseg.eval.metrics import area_accuracy  # noqa: E402
from toothseg.eval.vertex_level import refine  # noqa: E402
from toothseg.geometry.curvature import mean_curvature  # noqa: E402
from toothseg.geometry.labels import (  # noqa: E402
    face_labels_from_vertex_labels,
    vertex_labels_from_face_labels,
)
from toothseg.geometry.topology import dual_graph, mesh_edges  # noqa: E402

DATA = Path(os.environ.get("TOOTHSEG_SHARED", ROOT.parent / "shared")) / "data" / "iosseg-train"


def shrink_on_mesh(v: np.ndarray, f: np.ndarray, inst: np.ndarray, mm: float) -> np.ndarray:
    """Set to 0 every tooth vertex within ``mm`` (geodesic) of its region's boundary."""
    e, _ = mesh_edges(f)
    a, b = e[:, 0], e[:, 1]
    n = len(v)
    length = np.linalg.norm(v[a] - v[b], axis=1)
    diff = inst[a] != inst[b]
    bd = np.zeros(n, bool)
    bd[a[diff]] = True
    bd[b[diff]] = True
    same = ~diff
    g = sp.csr_matrix(
        (np.r_[length[same], length[same]], (np.r_[a[same], b[same]], np.r_[b[same], a[same]])),
        shape=(n, n),
    )
    d = dijkstra(g, indices=np.flatnonzero(bd), min_only=True, limit=mm + 1e-9)
    out = inst.copy()
    out[np.isfinite(d) & (inst > 0)] = 0
    return out


def load(name: str) -> tuple[np.ndarray, np.ndarray, dict]:
    import trimesh

    m = trimesh.load(DATA / f"{name}.ply", process=False)
    with open(DATA / f"{name}.json") as fh:
        d = json.load(fh)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64), d


def case_mesh(name: str, shrink_mm: float) -> dict:
    v, f, d = load(name)
    inst = np.asarray(d["instances"], np.int64)
    lab = np.asarray(d["labels"], np.int64)
    lut = np.zeros(inst.max() + 1, np.int64)
    lut[inst] = lab
    pre = shrink_on_mesh(v, f, inst, shrink_mm)
    fl = np.asarray(d["face_labels"], np.int64)
    return {
        "v": v,
        "f": f,
        "fl": fl,
        "pre_v": pre,
        "pre_f": face_labels_from_vertex_labels(f, pre),
        "lut": lut,
        "H": mean_curvature(v, f),
        "gt_v": lab,
    }


def case_synthetic(n_faces: int, shrink_mm: float) -> dict:
    from toothseg.eval.synthetic import make_jaw

    jaw = make_jaw("lower", n_faces=n_faces, seed=1)
    v, f = jaw.mesh.vertices, jaw.mesh.faces
    inst = np.asarray(jaw.instances, np.int64)
    lut = np.zeros(inst.max() + 1, np.int64)
    lut[inst] = np.asarray(jaw.labels, np.int64)
    pre = shrink_on_mesh(v, f, inst, shrink_mm)
    return {
        "v": v,
        "f": f,
        "fl": np.asarray(jaw.face_labels, np.int64),
        "pre_v": pre,
        "pre_f": face_labels_from_vertex_labels(f, pre),
        "lut": lut,
        "H": mean_curvature(v, f),
        "gt_v": np.asarray(jaw.labels, np.int64),
    }


def case_image(name: str, shrink_px: int, bary: bool) -> dict:
    from toothseg.auto.backproject import image_to_faces
    from toothseg.auto.inference import oracle_instances
    from toothseg.auto.pipeline import prepare_scan, work_face_labels
    from toothseg.eval.vertex_level import image_to_vertices

    _, _, d = load(name)
    prep = prepare_scan(DATA / f"{name}.ply")
    w = prep.work
    wl = work_face_labels(w, np.asarray(d["face_labels"]))
    uniq, wl_inst = np.unique(wl, return_inverse=True)
    if uniq[0] != 0:
        uniq, wl_inst = np.r_[0, uniq], wl_inst + 1
    mask = oracle_instances(wl_inst.reshape(-1), prep.gimage.pix2face, shrink_px)
    p2f = prep.gimage.pix2face
    pre = image_to_vertices(
        mask, p2f, w.faces, len(w.vertices), bary=prep.gimage.bary if bary else None
    )
    pre_f = image_to_faces(mask, p2f, w.faces)
    gt_v = vertex_labels_from_face_labels(w.faces, wl, len(w.vertices))
    return {
        "v": w.vertices,
        "f": w.faces,
        "fl": wl.astype(np.int64),
        "pre_v": pre.astype(np.int64),
        "pre_f": pre_f.astype(np.int64),
        "lut": uniq,
        "H": prep.curvature,
        "gt_v": gt_v,
    }


def _score(v: np.ndarray, f: np.ndarray, fl: np.ndarray, pf: np.ndarray) -> dict:
    return {
        "acc": area_accuracy(v, f, fl, pf, true_on="faces", pred_on="faces"),
        "dcd": float(dcd(v, f, fl, pf, true_on="faces", pred_on="faces")),
    }


def run(names: list[str], args: argparse.Namespace) -> list[dict]:
    rows = []
    for name in names:
        if args.synthetic:
            c = case_synthetic(args.synthetic, args.shrink_mm)
        elif args.mode == "mesh":
            c = case_mesh(name, args.shrink_mm)
        else:
            c = case_image(name, args.shrink_px, not args.no_bary)
        v, f, fl, lut, H = c["v"], c["f"], c["fl"], c["lut"], c["H"]
        row: dict = {"scan": name, "faces": len(f)}
        row["pre_acc"] = area_accuracy(
            v, f, fl, lut[c["pre_v"]], true_on="faces", pred_on="vertices"
        )
        row["pre_face_acc"] = area_accuracy(
            v, f, fl, lut[c["pre_f"]], true_on="faces", pred_on="faces"
        )
        row["ceiling_v"] = _score(v, f, fl, face_labels_from_vertex_labels(f, c["gt_v"]))
        g = dual_graph(v, f) if "face" in args.level or "face-v" in args.level else None
        for cap in args.capacity:
            for bw in args.band_mm:
                if "vertex" in args.level:
                    t0 = time.perf_counter()
                    out = refine(v, f, c["pre_v"], H, capacity=cap, band_mm=bw)
                    dt = time.perf_counter() - t0
                    row[f"vertex:{cap}@{bw:g}"] = _score(
                        v, f, fl, face_labels_from_vertex_labels(f, lut[out])
                    )
                    row[f"vertex:{cap}@{bw:g}"]["s"] = dt
                if g is not None:
                    t0 = time.perf_counter()
                    out_f = refine_faces(
                        v,
                        f,
                        c["pre_f"],
                        H,
                        capacity=cap,
                        band_mm=bw,
                        on="faces",
                        smooth=not args.no_smooth,
                        graph=g,
                    )
                    dt = time.perf_counter() - t0
                    pf = lut[out_f]
                    if "face" in args.level:
                        row[f"face:{cap}@{bw:g}"] = _score(v, f, fl, pf)
                        row[f"face:{cap}@{bw:g}"]["s"] = dt
                    if "face-v" in args.level:
                        pv = vertex_labels_from_face_labels(f, pf, len(v))
                        row[f"face-v:{cap}@{bw:g}"] = _score(
                            v, f, fl, face_labels_from_vertex_labels(f, pv)
                        )
                        row[f"face-v:{cap}@{bw:g}"]["s"] = dt
        rows.append(row)
        cells = " ".join(
            f"{k}: {r['acc'] * 100:.2f}% {r['dcd']:.3f}mm" + (f" {r['s']:.2f}s" if "s" in r else "")
            for k, r in row.items()
            if isinstance(r, dict)
        )
        print(f"{name} ({len(f)} faces) pre {row['pre_acc'] * 100:.2f}% | {cells}", flush=True)
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--mode", choices=["mesh", "image"], default="mesh")
    ap.add_argument("--split", choices=["tune", "report", "all"], default="all")
    ap.add_argument("--shrink-mm", type=float, default=1.0)
    ap.add_argument("--shrink-px", type=int, default=2)
    ap.add_argument("--band-mm", type=float, nargs="+", default=[3.0])
    ap.add_argument("--capacity", nargs="+", default=["curvature", "fcc"])
    ap.add_argument(
        "--level", nargs="+", choices=["vertex", "face", "face-v"], default=["vertex", "face"]
    )
    ap.add_argument("--no-smooth", action="store_true", help="refine_faces without the 1-face fill")
    ap.add_argument("--no-bary", action="store_true", help="image mode: unweighted pixel votes")
    ap.add_argument("--synthetic", type=int, default=0, help="n_faces of one synthetic jaw instead")
    ap.add_argument("--scans", nargs="+", default=None, help="explicit scan names (e.g. 007_L)")
    ap.add_argument("--json", type=Path, default=None, help="write the per-scan rows here")
    args = ap.parse_args(argv)
    if args.synthetic:
        names = [f"synthetic{args.synthetic}"]
    else:
        if not (DATA / "007_U.ply").exists():
            print(f"real scans not found in {DATA}", file=sys.stderr)
            return 2
        patients = sorted({p.stem.split("_")[0] for p in DATA.glob("*_U.ply")})[:10]
        split = {"tune": patients[:5], "report": patients[5:], "all": patients}[args.split]
        names = args.scans or [f"{p}_{j}" for p in split for j in ("L", "U")]
    rows = run(names, args)
    print("\nmean over", len(rows), "scans:")
    for k in rows[0]:
        if isinstance(rows[0][k], dict):
            acc = np.mean([r[k]["acc"] for r in rows]) * 100
            dc = np.mean([r[k]["dcd"] for r in rows])
            s = np.mean([r[k].get("s", np.nan) for r in rows])
            print(f"  {k:22s} accuracy {acc:6.2f}%  DCD {dc:.3f} mm  refine {s:.3f} s/scan")
    print(f"  preliminary (vertices) accuracy {np.mean([r['pre_acc'] for r in rows]) * 100:6.2f}%")
    print(
        "  preliminary (faces)    accuracy "
        f"{np.mean([r['pre_face_acc'] for r in rows]) * 100:6.2f}%"
    )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
