"""Learned FDI numbering, held out by patient fold, on perfect (true) segmentations.

For each of 5 patient folds (``toothseg.training.cv.patient_folds(seed=0)``, the U and
L scan of a patient in the same fold) the tooth classifier of
:mod:`toothseg.auto.fdi_model` is trained on the other folds' scans
(:mod:`toothseg.training.fdi_train`); its temperature is fitted on the out-of-fold
predictions of the *other* folds' models (cross-fitted, so no scan calibrates its own
confidence). Every held-out scan's true teeth are then numbered by
:func:`toothseg.auto.fdi.assign_fdi_details` (jaw detected, not given) with that fold's
classifier, without hints, with ``missing_teeth`` = every code of the jaw absent from
the annotation, and after removing 1-3 random teeth (missing-tooth robustness).
The width DP (``method="width"``; its constants were fitted on all 120 scans, so it
is in-sample) is scored on the same scans for comparison.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_fdi.py [--folds 5] [--ship]

Writes benchmarks/results/fdi.md, fdi_reliability.png, fdi_cv.json; fold models to
~/.cache/toothseg/fdi_cv/fold{k}.npz; ``--ship`` also trains on all 120 scans and
writes models/toothseg_fdi.npz.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "iosseg-train"
CV_DIR = Path.home() / ".cache" / "toothseg" / "fdi_cv"


def load_all(data: Path, limit: int | None = None) -> list[dict]:
    from toothseg.training.dataset import list_scans, load_scan_mesh, read_labels

    out = []
    for rec in list_scans(data)[:limit]:
        mesh = load_scan_mesh(rec.mesh_path)
        v, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
        lab = read_labels(rec.label_path, len(v), len(f))
        out.append(
            {
                "name": rec.name,
                "patient": rec.patient,
                "v": v,
                "f": f,
                "labels": np.asarray(lab["labels"], np.int64),
                "face_labels": np.asarray(lab["face_labels"], np.int64),
            }
        )
    return out


def number_scan(
    s: dict,
    clf,
    labels: np.ndarray | None = None,
    method: str = "learned",
    hint: bool = False,
    bonus: float | None = None,
) -> dict:
    """Number the true teeth of scan ``s`` (optionally with some removed); score them."""
    from toothseg.auto.fdi import assign_fdi_details, valid_fdi_codes
    from toothseg.eval.metrics import area_accuracy

    if bonus is not None:  # e.g. 0: the classifier alone
        saved, clf.dp_bonus = clf.dp_bonus, bonus
        try:
            return number_scan(s, clf, labels, method, hint)
        finally:
            clf.dp_bonus = saved

    lab = s["labels"] if labels is None else labels
    ids = np.unique(lab[lab > 0])
    inst = np.where(lab > 0, np.searchsorted(ids, lab) + 1, 0)
    jaw = "upper" if ids[0] < 30 else "lower"
    missing = sorted(valid_fdi_codes(jaw) - set(ids.tolist())) if hint else None
    d = assign_fdi_details(
        s["v"], s["f"], inst, method=method, classifier=clf, missing_teeth=missing
    )
    ours = {int(ids[i - 1]): int(c) for i, c in d.fdi.items()}
    conf = {int(ids[i - 1]): float(c) for i, c in d.confidence.items()}
    row = {
        "name": s["name"],
        "jaw_ok": d.jaw == jaw,
        "truth": ids.tolist(),
        "ours": ours,
        "conf": conf,
        "numbering_confidence": d.numbering_confidence,
        "warnings": d.warnings,
    }
    if labels is None:
        fl = s["face_labels"]
        lut = np.zeros(max(int(fl.max()), int(ids.max())) + 1, np.int64)
        for t, c in ours.items():
            lut[t] = c
        row["accuracy"] = float(
            area_accuracy(s["v"], s["f"], fl, lut[fl], true_on="faces", pred_on="faces")
        )
    row["n_ok"] = sum(ours.get(t) == t for t in row["truth"])
    return row


def summary(rows: list[dict]) -> dict:
    n = sum(len(r["truth"]) for r in rows)
    ok = sum(r["n_ok"] for r in rows)
    full = sum(r["n_ok"] == len(r["truth"]) for r in rows)
    out = {
        "scans": len(rows),
        "teeth": n,
        "teeth_ok": ok,
        "scans_full": full,
        "jaw_ok": sum(r["jaw_ok"] for r in rows),
    }
    if rows and "accuracy" in rows[0]:
        acc = np.array([r["accuracy"] for r in rows])
        out.update(
            eq14_mean=float(acc.mean()), eq14_min=float(acc.min()), under93=int((acc < 0.93).sum())
        )
    return out


def reliability(rows: list[dict], bins: np.ndarray) -> list[dict]:
    c = np.array([r["conf"].get(t, 0.0) for r in rows for t in r["truth"] if t in r["ours"]])
    y = np.array([r["ours"][t] == t for r in rows for t in r["truth"] if t in r["ours"]])
    out = []
    for lo, hi in zip(bins[:-1], bins[1:], strict=True):
        m = (c >= lo) & ((c < hi) if hi < 1 else (c <= hi))
        out.append(
            {
                "lo": float(lo),
                "hi": float(hi),
                "n": int(m.sum()),
                "conf": float(c[m].mean()) if m.any() else float("nan"),
                "acc": float(y[m].mean()) if m.any() else float("nan"),
            }
        )
    return out


def plot_reliability(tab: list[dict], scan_tab: list[dict], path: Path) -> None:
    """Reliability diagram as PNG (Pillow, drawn by hand: no plotting library needed)."""
    from PIL import Image, ImageDraw

    w, h, m = 900, 440, 50
    img = Image.new("RGB", (w, h), "white")
    dr = ImageDraw.Draw(img)
    for k, (tb, title) in enumerate(
        ((tab, "per tooth: fdi_confidence"), (scan_tab, "per scan: numbering_confidence"))
    ):
        x0 = m + k * (w // 2)
        sz = w // 2 - 2 * m

        def px(a: float, b: float, x0: int = x0, sz: int = sz) -> tuple[float, float]:
            return x0 + a * sz, h - m - b * sz

        dr.rectangle([px(0, 1), px(1, 0)], outline="black")
        dr.line([px(0, 0), px(1, 1)], fill=(150, 150, 150))
        for r in tb:
            if r["n"] == 0:
                continue
            dr.rectangle(
                [px(r["lo"], r["acc"]), px(r["hi"], 0)], outline=(30, 80, 200), fill=(150, 180, 240)
            )
            cx, cy = px(r["conf"], r["acc"])
            dr.ellipse([cx - 3, cy - 3, cx + 3, cy + 3], fill=(200, 30, 30))
            tx, ty = px(r["lo"], 0)
            dr.text((tx + 2, ty - 12), str(r["n"]), fill="black")
        for t in (0.0, 0.5, 1.0):
            a, b = px(t, 0)
            dr.text((a - 6, b + 4), f"{t:.1f}", fill="black")
            a, b = px(0, t)
            dr.text((a - 28, b - 6), f"{t:.1f}", fill="black")
        dr.text(
            (x0, 12), title + " (bars: accuracy, dots: mean confidence, n per bin)", fill="black"
        )
        dr.text((x0 + sz // 2 - 30, h - 18), "confidence", fill="black")
    img.save(path)


#: the held-out rows of the previous model (MLP + width-DP vote whose constants were fitted on
#: all 120 scans), measured by this script before the structured model, kept for comparison
PREVIOUS_ROWS = [
    "| previous: MLP + in-sample width-DP vote, no hints | 1622/1675 (96.84 %) | "
    "105/120 (87.50 %) | 98.43 % | 72.13 % | 8 | 120/120 |",
    "| previous: MLP + in-sample width-DP vote, `missing_teeth` = the absent codes | "
    "1667/1675 (99.52 %) | 118/120 (98.33 %) | 99.82 % | 78.94 % | 1 | 120/120 |",
    "| previous: MLP alone (fully held out) | 1599/1675 (95.46 %) | 98/120 (81.67 %) | "
    "97.60 % | 63.88 % | 12 | 120/120 |",
    "| previous: MLP + width-DP vote, 1-3 random true teeth removed | 2697/2875 (93.81 "
    "%) | 192/240 (80.00 %) | | | | 240/240 |",
]
PREVIOUS_CALIBRATION = (
    "previous model: teeth with `fdi_confidence` >= 0.9: 1430/1455 (98.28 %) right, ECE 0.0258"
)


def chain_nll(clf, recs: list[dict], temps: np.ndarray) -> np.ndarray:
    """Summed NLL of the true labels' marginals (their ``fdi_confidence``) per temperature."""
    from toothseg.auto.fdi_model import (
        chain_assignment,
        chain_drop_probs,
        chain_potentials,
        side_pos_label,
    )

    out = np.zeros(len(temps))
    saved = clf.temperature
    try:
        for r in recs:
            o = np.argsort(r["desc"][:, 0], kind="stable")
            true = np.array(
                [
                    side_pos_label(int(sg), int(p))
                    for sg, p in zip(r["sigma"][o], r["pos"][o], strict=True)
                ]
            )
            if len(true) > 1 and np.any(np.diff(true) <= 0):
                continue  # an annotation out of arch order (036_L's fragment "38")
            d = r["desc"][o]
            for g, temp in enumerate(temps):
                clf.temperature = float(temp)
                m = chain_assignment(
                    *chain_potentials(d, r["upper"], clf), drop_prob=chain_drop_probs(d, clf)
                ).marginals
                out[g] -= np.log(np.maximum(m[np.arange(len(true)), true], 1e-12)).sum()
    finally:
        clf.temperature = saved
    return out


def main() -> None:
    from toothseg.auto.fdi_model import ToothClassifier
    from toothseg.training.cv import patient_folds
    from toothseg.training.fdi_train import chain_sequences, scan_record, train_chain

    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=str(DATA))
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--aug", type=int, default=6)
    ap.add_argument("--epochs", type=int, default=80)
    ap.add_argument("--hidden", type=int, default=32)
    ap.add_argument("--pair-hidden", type=int, default=8)
    ap.add_argument("--wd", type=float, default=0.05)
    ap.add_argument("--aux", type=float, default=0.3)
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument(
        "--records", default=None, help="cache of the descriptor records (written if absent)"
    )
    ap.add_argument("--ship", action="store_true")
    ap.add_argument(
        "--eval-only",
        action="store_true",
        help="score the fold models of an earlier run (~/.cache/toothseg/fdi_cv) instead of "
        "training them",
    )
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "fdi.md"))
    args = ap.parse_args()
    t0 = time.time()
    scans = load_all(Path(args.data), args.limit)
    rng = np.random.default_rng(0)
    cache = Path(args.records) if args.records else None
    if cache is not None and cache.is_file():  # the records of an earlier run of this same loop
        import pickle

        recs = [
            {k: r[k] for k in ("desc", "sigma", "pos", "codes", "upper", "scan", "aug")}
            for r in pickle.loads(cache.read_bytes())
        ]
        for s in scans:  # replay the random draws of the loop below
            codes = np.unique(s["labels"][s["labels"] > 0])
            for _ in range(args.aug):
                rng.choice(codes, size=min(int(rng.integers(1, 4)), len(codes) - 4), replace=False)
    else:
        recs = []
        for si, s in enumerate(scans):
            codes = np.unique(s["labels"][s["labels"] > 0])
            recs.append({**scan_record(s["v"], s["f"], s["labels"]), "scan": si, "aug": 0})
            for a in range(args.aug):
                drop = rng.choice(
                    codes, size=min(int(rng.integers(1, 4)), len(codes) - 4), replace=False
                ).tolist()
                recs.append(
                    {**scan_record(s["v"], s["f"], s["labels"], drop), "scan": si, "aug": a + 1}
                )
        if cache is not None:
            import pickle

            cache.write_bytes(pickle.dumps(recs))
    print(f"descriptors: {len(recs)} records in {time.time() - t0:.0f} s", flush=True)
    fold = patient_folds([s["patient"] for s in scans], args.folds, 0)
    scales = (0.9, 1.0, 1.1)
    hp = dict(
        hidden=args.hidden,
        pair_hidden=args.pair_hidden,
        epochs=args.epochs,
        wd=args.wd,
        aux=args.aux,
    )
    clfs = {}
    for k in range(args.folds):
        if (
            args.eval_only
        ):  # the fold models of an earlier run (training does not depend on the numbering)
            clfs[k] = ToothClassifier.load(CV_DIR / f"fold{k}.npz")
            continue
        tr = [r for r in recs if fold[r["scan"]] != k]
        clfs[k] = train_chain(chain_sequences(tr, scales), seed=k, **hp)
        print(f"fold {k} trained ({time.time() - t0:.0f} s)", flush=True)
    # temperature of fold k: the one minimising the NLL of the true numbering's marginals (the
    # fdi_confidence itself) on the OTHER folds' held-out scans, each scored by its own fold's
    # model: cross-fitted, so no scan calibrates the confidence it is scored with
    grid = np.array([1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 5.0, 6.0, 8.0])
    nll = np.stack(
        [
            chain_nll(clfs[k], [r for r in recs if r["aug"] == 0 and fold[r["scan"]] == k], grid)
            for k in range(args.folds)
        ]
    )
    temps = {}
    for k in range(args.folds):
        others = [j for j in range(args.folds) if j != k]
        temps[k] = float(grid[int(np.argmin(nll[others].sum(0)))])
        clfs[k].temperature = temps[k]
    ship_temp = float(grid[int(np.argmin(nll.sum(0)))])
    print(f"temperatures {temps}, shipped {ship_temp:g} ({time.time() - t0:.0f} s)", flush=True)
    CV_DIR.mkdir(parents=True, exist_ok=True)
    for k, c in clfs.items():
        c.meta = {"fold": str(k), "folds": str(args.folds)}
        c.save(CV_DIR / f"fold{k}.npz")
    rows_width = [number_scan(s, None, method="width") for s in scans]
    rows, rows_hint, rows_drop = [], [], []
    for si, s in enumerate(scans):
        clf = clfs[int(fold[si])]
        r = number_scan(s, clf)
        r["fold"] = int(fold[si])
        rows.append(r)
        rows_hint.append(number_scan(s, clf, hint=True))
        codes = np.unique(s["labels"][s["labels"] > 0])
        for _ in range(2):
            drop = rng.choice(codes, size=int(rng.integers(1, 4)), replace=False)
            lab = np.where(np.isin(s["labels"], drop), 0, s["labels"])
            rows_drop.append(number_scan(s, clf, labels=lab))
        bad = [
            f"{t}->{r['ours'].get(t, 0)}({r['conf'].get(t, 0):.2f})"
            for t in r["truth"]
            if r["ours"].get(t) != t
        ]
        print(
            f"{s['name']} fold {fold[si]} ok {r['n_ok']}/{len(r['truth'])} "
            f"nc={r['numbering_confidence']:.3f} {' '.join(bad)}",
            flush=True,
        )
    S, H, D, W = summary(rows), summary(rows_hint), summary(rows_drop), summary(rows_width)
    per_fold = []
    for k in range(args.folds):
        F = summary([r for r in rows if r["fold"] == k])
        per_fold.append(
            f"| {k} | {temps[k]:g} | {F['teeth_ok']}/{F['teeth']} "
            f"({100 * F['teeth_ok'] / F['teeth']:.2f} %) | "
            f"{F['scans_full']}/{F['scans']} | {F['eq14_mean'] * 100:.2f} % |"
        )
    bins = np.array([0, 0.3, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.99, 1.0])
    tab = reliability(rows, bins)
    nc = np.array([r["numbering_confidence"] for r in rows])
    full = np.array([r["n_ok"] == len(r["truth"]) for r in rows])
    scan_tab = []
    for lo, hi in zip(bins[:-1], bins[1:], strict=True):
        m = (nc >= lo) & ((nc < hi) if hi < 1 else (nc <= hi))
        scan_tab.append(
            {
                "lo": float(lo),
                "hi": float(hi),
                "n": int(m.sum()),
                "conf": float(nc[m].mean()) if m.any() else float("nan"),
                "acc": float(full[m].mean()) if m.any() else float("nan"),
            }
        )
    c_all = np.array([r["conf"].get(t, 0.0) for r in rows for t in r["truth"] if t in r["ours"]])
    y_all = np.array([r["ours"][t] == t for r in rows for t in r["truth"] if t in r["ours"]])
    hi90 = c_all >= 0.9
    ece = sum(b["n"] * abs(b["acc"] - b["conf"]) for b in tab if b["n"]) / max(1, len(c_all))
    png = Path(args.out).with_name("fdi_reliability.png")
    plot_reliability(tab, scan_tab, png)

    def pct(a: int, b: int) -> str:
        return f"{a}/{b} ({100 * a / max(b, 1):.2f} %)"

    def row(name: str, X: dict) -> str:
        if "eq14_mean" not in X:
            return (
                f"| {name} | {pct(X['teeth_ok'], X['teeth'])} | "
                f"{pct(X['scans_full'], X['scans'])} | | | | {X['jaw_ok']}/{X['scans']} |"
            )
        return (
            f"| {name} | {pct(X['teeth_ok'], X['teeth'])} | {pct(X['scans_full'], X['scans'])} | "
            f"{X['eq14_mean'] * 100:.2f} % | {X['eq14_min'] * 100:.2f} % | "
            f"{X['under93']} | {X['jaw_ok']}/{X['scans']} |"
        )

    lines = [
        "# Learned FDI numbering, held out by patient fold (true segmentation)",
        "",
        "Rerun: `OMP_NUM_THREADS=1 .venv/bin/python "
        f"benchmarks/bench_fdi.py{' --ship' if args.ship else ''}` "
        f"({args.folds} patient folds, seed 0; {args.aug} augmented copies per scan "
        "with 1-3 teeth removed, lengths x 0.9/1.0/1.1; structured model: tooth MLP "
        f"{args.hidden}-{args.hidden}, pair MLP {args.pair_hidden}, "
        f"weight decay {args.wd}, auxiliary per-tooth loss {args.aux}, {args.epochs} epochs; "
        f"{time.time() - t0:.0f} s on this machine).",
        "",
        "The structured model (`toothseg.auto.fdi_model.chain_assignment`) scores a "
        "numbering as a chain:",
        "per-tooth scores of a small MLP over context features in mm, plus learned "
        "transition scores",
        "between consecutive numbered teeth (the free arch length between them in mm: a "
        "contact, an",
        "extraction space or a missing incisor) and learned scores of the first / last "
        "label of the",
        "arch (how many teeth a side has). It is trained by the chain likelihood, not per tooth.",
        "**Every number below is fully held out**: each scan is numbered by the model "
        "of the fold that",
        "never saw its patient, and the only other fitted constant, the temperature T, "
        "is cross-fitted",
        "(fold k's T minimises the NLL of the true numbers' `fdi_confidence` on the other folds'",
        "held-out scans). The width DP no longer votes (its constants were fitted on "
        "all 120 scans).",
        "The jaw is detected, not given.",
        "",
        "| numbering | teeth right | scans fully right | Eq. 14 mean | worst | scans < "
        "93 % | jaw |",
        "|---|---|---|---|---|---|---|",
        row("structured, no hints", S),
        row("structured, `missing_teeth` = the absent codes", H),
        row("structured, 1-3 random true teeth removed (2 draws per scan)", D),
        row("width DP alone (in-sample constants)", W),
        *PREVIOUS_ROWS,
        "",
        "By fold (no hints):",
        "",
        "| fold | T | teeth right | scans fully right | Eq. 14 mean |",
        "|---|---|---|---|---|",
        *per_fold,
        "",
        "With a perfect segmentation the official TIR equals the fraction of teeth "
        "right (every true",
        "tooth is matched to its own instance at distance 0).",
        "",
        "## Calibration of `fdi_confidence` (held out)",
        "",
        "- teeth with `fdi_confidence` >= 0.9: "
        f"{pct(int(y_all[hi90].sum()), int(hi90.sum()))} right "
        f"({hi90.mean() * 100:.1f} % of the teeth); below 0.9: "
        f"{pct(int(y_all[~hi90].sum()), int((~hi90).sum()))} right",
        f"- expected calibration error (bins below): {ece:.4f}",
        f"- {PREVIOUS_CALIBRATION}",
        f"- reliability diagram: `benchmarks/results/{png.name}`",
        "",
        "| fdi_confidence | teeth | mean confidence | accuracy |",
        "|---|---|---|---|",
    ]
    lines += [
        f"| [{b['lo']:.2f}, {b['hi']:.2f}{']' if b['hi'] >= 1 else ')'} | {b['n']} | "
        f"{b['conf']:.3f} | {b['acc']:.3f} |"
        for b in tab
    ]
    lines += [
        "",
        "| numbering_confidence | scans | mean confidence | fully right |",
        "|---|---|---|---|",
    ]
    lines += [
        f"| [{b['lo']:.2f}, {b['hi']:.2f}{']' if b['hi'] >= 1 else ')'} | {b['n']} | "
        f"{b['conf']:.3f} | {b['acc']:.3f} |"
        for b in scan_tab
    ]
    lines += [
        "",
        "## Scans not fully right (no hints)",
        "",
        "| scan | fold | Eq. 14 | numbering_confidence | annotated → ours (fdi_confidence) |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        diff = [
            f"{t}→{r['ours'].get(t, 0) or '–'} ({r['conf'].get(t, 0):.2f})"
            for t in r["truth"]
            if r["ours"].get(t) != t
        ]
        if diff:
            lines.append(
                f"| {r['name']} | {r['fold']} | {r['accuracy'] * 100:.1f} % | "
                f"{r['numbering_confidence']:.3f} | {', '.join(diff)} |"
            )
    if args.eval_only:
        clf = ToothClassifier.load(ROOT / "models" / "toothseg_fdi.npz")
        lines += [
            "",
            f"Shipped `models/toothseg_fdi.npz`: trained on all {len(scans)} scans, temperature "
            f"{clf.temperature:g} (the NLL-best on all folds' held-out scans), no width-DP vote.",
        ]
    elif args.ship:
        clf = train_chain(chain_sequences(recs, scales), seed=0, **hp)
        clf.temperature = ship_temp
        clf.meta = {
            "scans": str(len(scans)),
            "aug": str(args.aug),
            "epochs": str(args.epochs),
            "hidden": f"{args.hidden},{args.hidden}",
            "pair_hidden": str(args.pair_hidden),
            "weight_decay": str(args.wd),
            "aux": str(args.aux),
            "scales": "0.9,1.0,1.1",
            "seed": "0",
            "recipe": "benchmarks/bench_fdi.py --ship (toothseg.training.fdi_train.train_chain)",
        }
        clf.save(ROOT / "models" / "toothseg_fdi.npz")
        lines += [
            "",
            f"Shipped `models/toothseg_fdi.npz`: trained on all {len(scans)} scans, temperature "
            f"{clf.temperature:g} (the NLL-best on all folds' held-out scans), no width-DP vote.",
        ]
    Path(args.out).write_text("\n".join(lines) + "\n")
    Path(args.out).with_name("fdi_cv.json").write_text(
        json.dumps({"rows": rows, "hint": rows_hint, "width": rows_width}, default=str)
    )
    print("\n".join(lines[:30]))


if __name__ == "__main__":
    main()
