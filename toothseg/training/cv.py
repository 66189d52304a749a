"""Cross-validation of the tooth U-Net, split by patient (paper 000 §4.1).

The upper and lower scan of one patient (``NNN_U`` / ``NNN_L``) are always in the
same fold.  Each fold trains on the other folds' real scans (plus optional
synthetic jaws, which never enter validation), then reports

* pixel metrics at the training resolution against the shrunk masks
  (:func:`toothseg.training.train.evaluate`), and
* end-to-end metrics on the original meshes through back-projection, max-flow
  refinement and FDI numbering (:func:`toothseg.auto.pipeline.segment` with the fold's
  exported ONNX model, scored by :func:`toothseg.eval.metrics.evaluate_labels`), when
  those modules are importable.

Usage::

    python -m toothseg.training.cv DATA_DIR --folds 5 --minutes 6
        --out benchmarks/results/training_cv.md
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from toothseg.training.dataset import build_cache, default_cache_dir, list_scans, read_labels
from toothseg.training.dataset_targets import Arrays, load_arrays
from toothseg.training.dataset_variants import build_synthetic_cache, build_variant_cache
from toothseg.training.train import TrainConfig, train_arrays


def patient_folds(patients: list[str], k: int = 5, seed: int = 0) -> np.ndarray:
    """Fold index of every scan, whole patients per fold.

    Parameters
    ----------
    patients : list of str
        Patient id of every scan.
    k : int
    seed : int

    Returns
    -------
    (len(patients),) int64 in [0, k)
    """
    uniq = sorted(set(patients))
    if len(uniq) < k:
        raise ValueError(f"{len(uniq)} patients cannot make {k} folds")
    order = np.random.default_rng(seed).permutation(len(uniq))
    fold_of = {uniq[j]: i % k for i, j in enumerate(order)}
    return np.asarray([fold_of[p] for p in patients], np.int64)


def subset(arr: Arrays, idx: np.ndarray) -> Arrays:
    """Rows ``idx`` of ``arr``."""
    return Arrays(
        arr.image[idx],
        arr.targets[idx],
        arr.instances[idx],
        arr.fill[idx],
        [arr.names[i] for i in idx],
        [arr.patients[i] for i in idx],
    )


def end_to_end(onnx_path: Path, data_dir: Path, names: list[str]) -> list[dict[str, Any]]:
    """Segment each named scan with the model and score it against its labels."""
    from toothseg.auto.pipeline import segment
    from toothseg.eval.metrics import evaluate_labels
    from toothseg.training.dataset import load_scan_mesh

    recs = {r.name: r for r in list_scans(data_dir)}
    rows = []
    for name in names:
        rec = recs[name]
        mesh = load_scan_mesh(rec.mesh_path)
        lab = read_labels(rec.label_path, mesh.n_vertices, mesh.n_faces)
        t0 = time.perf_counter()
        seg = segment(mesh, model=onnx_path)
        dt = time.perf_counter() - t0
        truth = {"labels": lab["labels"], "face_labels": lab["face_labels"]}
        doc = json.loads(Path(rec.label_path).read_text())
        if "instances" in doc:
            truth["instances"] = np.asarray(doc["instances"], np.int64)
        pred = {"labels": seg.labels, "instances": seg.instances, "face_labels": seg.face_labels}
        m = evaluate_labels(mesh.vertices, mesh.faces, truth, pred)
        rows.append(
            {
                "name": name,
                "accuracy": float(m["accuracy"]),
                "accuracy_instances": float(m["accuracy_instances"]),
                "dcd_mm": float(m["dcd_mm"]),
                "teeth_found_iou50": float(m["teeth_found_iou50"]),
                "fdi_correct": float(m["fdi_correct"]),
                "n_true_teeth": int(m["n_true_teeth"]),
                "seconds": round(dt, 2),
            }
        )
    return rows


def run_cv(
    data_dir: str | Path,
    k: int = 5,
    run_folds: list[int] | None = None,
    minutes: float | None = 6.0,
    cache: str | Path | None = None,
    synthetic: int = 0,
    seed: int = 0,
    e2e: bool = True,
    cfg_overrides: dict[str, Any] | None = None,
    log: Any = None,
    models_dir: str | Path | None = None,
    reuse_stale: bool = False,
    variants: int = 0,
) -> dict[str, Any]:
    """Patient-wise k-fold CV; returns per-fold and summary metrics.

    Each fold's model is saved as ``models_dir/fold{f}.onnx`` (default
    ``<cache>/../cv``) so the end-to-end evaluation can be rerun with
    :func:`end_to_end`.
    """
    log = log or (lambda s: print(s, file=sys.stderr, flush=True))
    data_dir = Path(data_dir)
    cdir = Path(cache) if cache is not None else default_cache_dir()
    paths = build_cache(data_dir, cdir, reuse_stale=reuse_stale)
    mdir = Path(models_dir) if models_dir is not None else cdir.parent / "cv"
    arr = load_arrays(paths)
    syn = load_arrays(build_synthetic_cache(synthetic, cdir, seed=seed)) if synthetic else None
    var = (
        load_arrays(build_variant_cache(data_dir, cdir, variants, seed=seed)) if variants else None
    )
    folds = patient_folds(arr.patients, k, seed)
    res: dict[str, Any] = {
        "k": k,
        "minutes_per_fold": minutes,
        "synthetic": synthetic,
        "variants": variants,
        "folds": [],
        "epochs_per_fold": (cfg_overrides or {}).get("epochs"),
    }
    for f in run_folds if run_folds is not None else list(range(k)):
        tr_idx, va_idx = np.nonzero(folds != f)[0], np.nonzero(folds == f)[0]
        tr = subset(arr, tr_idx)
        if syn is not None:
            tr = Arrays(
                np.concatenate([tr.image, syn.image]),
                np.concatenate([tr.targets, syn.targets]),
                np.concatenate([tr.instances, syn.instances]),
                np.concatenate([tr.fill, syn.fill]),
                tr.names + syn.names,
                tr.patients + syn.patients,
            )
        va = subset(arr, va_idx)
        if var is not None:  # resolution / noise variants of the training patients only
            keep = np.array([p not in set(va.patients) for p in var.patients])
            tv = subset(var, np.flatnonzero(keep))
            tr = Arrays(
                np.concatenate([tr.image, tv.image]),
                np.concatenate([tr.targets, tv.targets]),
                np.concatenate([tr.instances, tv.instances]),
                np.concatenate([tr.fill, tv.fill]),
                tr.names + tv.names,
                tr.patients + tv.patients,
            )
        assert not set(tr.patients) & set(va.patients), "patient leak between train and validation"
        cfg = TrainConfig(minutes=minutes, seed=seed + f, progress=False, **(cfg_overrides or {}))
        log(f"fold {f}: {len(tr_idx)} real train scans, {len(va_idx)} validation scans")
        net, summ = train_arrays(tr, va, cfg, log=log)
        row: dict[str, Any] = {"fold": f, "val_names": va.names, **summ}
        from toothseg.training.export import export_onnx

        onnx_path = mdir / f"fold{f}.onnx"
        export_onnx(
            net,
            onnx_path,
            cfg.outputs,
            scale=cfg.scale,
            verify=False,
            extra={"cv_fold": f"{f}/{k}", "cv_val": ",".join(va.names)},
        )
        row["model"] = str(onnx_path)
        if e2e:
            try:
                row["e2e"] = end_to_end(onnx_path, data_dir, va.names)
            except Exception as exc:  # the pipeline may be mid-change; keep the pixel metrics
                log(f"end-to-end metrics unavailable: {type(exc).__name__}: {exc}")
        res["folds"].append(row)
        log(
            json.dumps(
                {k_: v for k_, v in row.items() if k_ not in ("val_names", "e2e")}, default=str
            )
        )
    return res


def summarize(res: dict[str, Any]) -> dict[str, Any]:
    """Mean and worst fold of the main metrics."""
    out: dict[str, Any] = {}
    px = [r["val"]["pixel_acc"] for r in res["folds"]]
    out["pixel_acc_mean"], out["pixel_acc_worst_fold"] = float(np.mean(px)), float(np.min(px))
    for dec in ("cc", "ws"):
        if all(dec in r["val"] for r in res["folds"]):
            teeth = sum(r["val"][dec]["teeth"] for r in res["folds"])
            out[f"{dec}_found"] = sum(r["val"][dec]["found"] for r in res["folds"]) / max(teeth, 1)
            out[f"{dec}_merged"] = sum(r["val"][dec]["merged"] for r in res["folds"])
            out[f"{dec}_teeth"] = teeth
    if all("e2e" in r for r in res["folds"]) and res["folds"]:
        for key in ("accuracy", "dcd_mm", "teeth_found_iou50", "fdi_correct"):
            per_fold = [float(np.mean([s[key] for s in r["e2e"]])) for r in res["folds"]]
            allv = [s[key] for r in res["folds"] for s in r["e2e"]]
            worst = min(per_fold) if key != "dcd_mm" else max(per_fold)
            out[f"e2e_{key}_mean"] = float(np.mean(allv))
            out[f"e2e_{key}_worst_fold"] = worst
            out[f"e2e_{key}_worst_scan"] = min(allv) if key != "dcd_mm" else max(allv)
        out["e2e_scans_below_93"] = sum(
            s["accuracy"] < 0.93 for r in res["folds"] for s in r["e2e"]
        )
    return out


def to_markdown(res: dict[str, Any], summary: dict[str, Any], command: str) -> str:
    """A results page."""
    lines = ["# Tooth U-Net cross-validation (split by patient)", "", f"Command: `{command}`", ""]
    budget = (
        f"{res['epochs_per_fold']} epochs"
        if res.get("epochs_per_fold")
        else f"{res['minutes_per_fold']} min CPU"
    )
    lines += [
        f"- folds: {res['k']} (ran {len(res['folds'])}), {budget} per fold, "
        f"{res['synthetic']} synthetic jaws added to training",
        "",
    ]
    lines += [
        "| fold | steps | pixel acc | teeth | found cc | merged cc | found ws | merged "
        "ws | e2e acc | e2e DCD mm | e2e IoU>0.5 | FDI ok |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res["folds"]:
        v = r["val"]
        ws = v.get("ws", {"found": "-", "merged": "-"})
        e = r.get("e2e")
        ecols = ["-"] * 4
        if e:
            ecols = [
                f"{np.mean([s['accuracy'] for s in e]):.4f}",
                f"{np.mean([s['dcd_mm'] for s in e]):.3f}",
                f"{np.mean([s['teeth_found_iou50'] for s in e]):.4f}",
                f"{np.mean([s['fdi_correct'] for s in e]):.4f}",
            ]
        lines.append(
            f"| {r['fold']} | {r['steps']} | {v['pixel_acc']:.4f} | {v['cc']['teeth']} "
            f"| {v['cc']['found']} | "
            f"{v['cc']['merged']} | {ws['found']} | {ws['merged']} | " + " | ".join(ecols) + " |"
        )
    lines += ["", "Summary:", "", "```", json.dumps(summary, indent=1), "```", ""]
    return "\n".join(lines)


def add_fold_model_arguments(p: argparse.ArgumentParser, data_default: str) -> None:
    """The arguments of the benchmarks that re-score saved fold models
    (``--data --models --folds --seed --run``).
    """
    p.add_argument("--data", default=data_default)
    p.add_argument("--models", default=str(default_cache_dir().parent / "cv"))
    p.add_argument("--folds", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--run", type=int, nargs="*", default=None, help="fold indices (default: all with a model)"
    )


def saved_fold_models(args: argparse.Namespace) -> list[tuple[int, Path]]:
    """``(fold, model path)`` of the folds asked for in ``args`` whose ``fold{k}.onnx`` exists."""
    folds = args.run if args.run is not None else range(args.folds)
    paths = [(k, Path(args.models) / f"fold{k}.onnx") for k in folds]
    return [(k, path) for k, path in paths if path.exists()]


def build_parser() -> argparse.ArgumentParser:
    """Arguments of ``python -m toothseg.training.cv``."""
    p = argparse.ArgumentParser(prog="toothseg-cv")
    p.add_argument("data_dir")
    p.add_argument("--folds", type=int, default=5)
    p.add_argument(
        "--run", type=int, nargs="*", default=None, help="fold indices to run (default all)"
    )
    sched = p.add_mutually_exclusive_group()
    sched.add_argument(
        "--minutes", type=float, default=None, help="training minutes per fold (default 6)"
    )
    sched.add_argument(
        "--epochs",
        type=float,
        default=None,
        help="epochs per fold instead of minutes: the same steps on any CPU",
    )
    p.add_argument("--cache", default=None)
    p.add_argument("--synthetic", type=int, default=0)
    p.add_argument(
        "--variants",
        type=int,
        default=0,
        help="resolution / noise variants per real scan (training patients only)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--no-e2e", action="store_true")
    p.add_argument("--models-dir", default=None, help="where fold models are saved")
    p.add_argument(
        "--reuse-stale-cache",
        action="store_true",
        help="reuse cached images built by older pipeline code (development only)",
    )
    p.add_argument("--out", default=None, help="markdown results file")
    p.add_argument("--json", default=None, help="raw results JSON")
    return p


def main(argv: list[str] | None = None) -> int:
    """CLI: ``python -m toothseg.training.cv DATA_DIR [--folds 5] [--run 0 1] [--minutes 6]``."""
    a = build_parser().parse_args(argv)
    overrides: dict[str, Any] = {"threads": a.threads}
    if a.epochs is not None:
        overrides["epochs"] = a.epochs
    minutes = None if a.epochs is not None else (a.minutes if a.minutes is not None else 6.0)
    res = run_cv(
        a.data_dir,
        a.folds,
        a.run,
        minutes,
        a.cache,
        a.synthetic,
        a.seed,
        not a.no_e2e,
        cfg_overrides=overrides,
        models_dir=a.models_dir,
        reuse_stale=a.reuse_stale_cache,
        variants=a.variants,
    )
    summ = summarize(res)
    print(json.dumps(summ, indent=1))
    cmd = "python -m toothseg.training.cv " + " ".join(argv if argv is not None else sys.argv[1:])
    if a.out:
        Path(a.out).write_text(to_markdown(res, summ, cmd))
    if a.json:
        Path(a.json).write_text(
            json.dumps({"results": res, "summary": summ}, indent=1, default=str)
        )
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
