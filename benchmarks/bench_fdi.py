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
        out.append({"name": rec.name, "patient": rec.patient, "v": v, "f": f,
                    "labels": np.asarray(lab["labels"], np.int64), "face_labels": np.asarray(lab["face_labels"], np.int64)})
    return out


def number_scan(s: dict, clf, labels: np.ndarray | None = None, method: str = "learned", hint: bool = False,
                bonus: float | None = None) -> dict:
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
    d = assign_fdi_details(s["v"], s["f"], inst, method=method, classifier=clf, missing_teeth=missing)
    ours = {int(ids[i - 1]): int(c) for i, c in d.fdi.items()}
    conf = {int(ids[i - 1]): float(c) for i, c in d.confidence.items()}
    row = {
        "name": s["name"], "jaw_ok": d.jaw == jaw, "truth": ids.tolist(),
        "ours": ours, "conf": conf, "numbering_confidence": d.numbering_confidence,
        "warnings": d.warnings,
    }
    if labels is None:
        fl = s["face_labels"]
        lut = np.zeros(max(int(fl.max()), int(ids.max())) + 1, np.int64)
        for t, c in ours.items():
            lut[t] = c
        row["accuracy"] = float(area_accuracy(s["v"], s["f"], fl, lut[fl], true_on="faces", pred_on="faces"))
    row["n_ok"] = sum(ours.get(t) == t for t in row["truth"])
    return row


def summary(rows: list[dict]) -> dict:
    n = sum(len(r["truth"]) for r in rows)
    ok = sum(r["n_ok"] for r in rows)
    full = sum(r["n_ok"] == len(r["truth"]) for r in rows)
    out = {"scans": len(rows), "teeth": n, "teeth_ok": ok, "scans_full": full,
           "jaw_ok": sum(r["jaw_ok"] for r in rows)}
    if rows and "accuracy" in rows[0]:
        acc = np.array([r["accuracy"] for r in rows])
        out.update(eq14_mean=float(acc.mean()), eq14_min=float(acc.min()), under93=int((acc < 0.93).sum()))
    return out


def reliability(rows: list[dict], bins: np.ndarray) -> list[dict]:
    c = np.array([r["conf"].get(t, 0.0) for r in rows for t in r["truth"] if t in r["ours"]])
    y = np.array([r["ours"][t] == t for r in rows for t in r["truth"] if t in r["ours"]])
    out = []
    for lo, hi in zip(bins[:-1], bins[1:], strict=True):
        m = (c >= lo) & ((c < hi) if hi < 1 else (c <= hi))
        out.append({"lo": float(lo), "hi": float(hi), "n": int(m.sum()),
                    "conf": float(c[m].mean()) if m.any() else float("nan"),
                    "acc": float(y[m].mean()) if m.any() else float("nan")})
    return out


def plot_reliability(tab: list[dict], scan_tab: list[dict], path: Path) -> None:
    """Reliability diagram as PNG (Pillow, drawn by hand: no plotting library needed)."""
    from PIL import Image, ImageDraw

    w, h, m = 900, 440, 50
    img = Image.new("RGB", (w, h), "white")
    dr = ImageDraw.Draw(img)
    for k, (tb, title) in enumerate(((tab, "per tooth: fdi_confidence"), (scan_tab, "per scan: numbering_confidence"))):
        x0 = m + k * (w // 2)
        sz = w // 2 - 2 * m

        def px(a: float, b: float, x0: int = x0, sz: int = sz) -> tuple[float, float]:
            return x0 + a * sz, h - m - b * sz

        dr.rectangle([px(0, 1), px(1, 0)], outline="black")
        dr.line([px(0, 0), px(1, 1)], fill=(150, 150, 150))
        for r in tb:
            if r["n"] == 0:
                continue
            dr.rectangle([px(r["lo"], r["acc"]), px(r["hi"], 0)], outline=(30, 80, 200), fill=(150, 180, 240))
            cx, cy = px(r["conf"], r["acc"])
            dr.ellipse([cx - 3, cy - 3, cx + 3, cy + 3], fill=(200, 30, 30))
            tx, ty = px(r["lo"], 0)
            dr.text((tx + 2, ty - 12), str(r["n"]), fill="black")
        for t in (0.0, 0.5, 1.0):
            a, b = px(t, 0)
            dr.text((a - 6, b + 4), f"{t:.1f}", fill="black")
            a, b = px(0, t)
            dr.text((a - 28, b - 6), f"{t:.1f}", fill="black")
        dr.text((x0, 12), title + " (bars: accuracy, dots: mean confidence, n per bin)", fill="black")
        dr.text((x0 + sz // 2 - 30, h - 18), "confidence", fill="black")
    img.save(path)


def main() -> None:
    from toothseg.auto.fdi_model import (
        drop_probs,
        label_log_probs,
        ordered_assignment,
        side_pos_label,
    )
    from toothseg.training.cv import patient_folds
    from toothseg.training.fdi_train import samples, scan_record, train_mlp

    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=str(DATA))
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--aug", type=int, default=6)
    ap.add_argument("--epochs", type=int, default=60)
    ap.add_argument("--hidden", type=int, default=16)
    ap.add_argument("--wd", type=float, default=0.05)
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--ship", action="store_true")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "fdi.md"))
    args = ap.parse_args()
    t0 = time.time()
    scans = load_all(Path(args.data), args.limit)
    rng = np.random.default_rng(0)
    recs = []
    for si, s in enumerate(scans):
        codes = np.unique(s["labels"][s["labels"] > 0])
        recs.append({**scan_record(s["v"], s["f"], s["labels"]), "scan": si, "aug": 0})
        for a in range(args.aug):
            drop = rng.choice(codes, size=min(int(rng.integers(1, 4)), len(codes) - 4), replace=False).tolist()
            recs.append({**scan_record(s["v"], s["f"], s["labels"], drop), "scan": si, "aug": a + 1})
    print(f"descriptors: {len(recs)} records in {time.time() - t0:.0f} s", flush=True)
    fold = patient_folds([s["patient"] for s in scans], args.folds, 0)
    scales = (0.9, 1.0, 1.1)
    clfs = {}
    for k in range(args.folds):
        tr = [r for r in recs if fold[r["scan"]] != k]
        x, y = samples(tr, scales)
        clfs[k] = train_mlp(x, y, epochs=args.epochs, seed=k, hidden=args.hidden, wd=args.wd)
        print(f"fold {k}: {len(x)} samples ({time.time() - t0:.0f} s)", flush=True)
    # the width DP's labels of the true teeth (its vote enters the assignment as a bonus)
    rows_width = [number_scan(s, None, method="width") for s in scans]
    # temperature of fold k: the one minimising the NLL of the true numbering's marginals
    # (the fdi_confidence itself) on the OTHER folds' held-out scans, each scored by its own
    # fold's model: cross-fitted, so no scan calibrates the confidence it is scored with
    oof = [(r, rows_width[r["scan"]]) for r in recs if r["aug"] == 0]
    grid = np.array([1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 24.0, 32.0])
    bonuses = np.array([0.0, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0])
    nll = np.zeros((args.folds, len(grid), len(bonuses)))
    for r, w in oof:
        k = int(fold[r["scan"]])
        o = np.argsort(r["desc"][:, 0], kind="stable")
        true = np.array([side_pos_label(int(sg), int(p)) for sg, p in zip(r["sigma"], r["pos"], strict=True)])[o]
        qs = {int(c) // 10: int(sg) for c, sg in zip(r["codes"], r["sigma"], strict=True)}
        vote = np.zeros((len(o), 16))
        for i, c in enumerate(r["codes"].tolist()):
            pc = w["ours"].get(c)
            if pc and pc // 10 in qs:
                vote[i, side_pos_label(qs[pc // 10], pc % 10)] = 1.0
        drop = drop_probs(r["desc"])[o]
        for g, temp in enumerate(grid):
            clfs[k].temperature = float(temp)
            lp = label_log_probs(r["desc"], r["upper"], clfs[k])
            for b, beta in enumerate(bonuses):
                m = ordered_assignment((lp + beta * vote)[o], drop_prob=drop).marginals
                nll[k, g, b] -= np.log(np.maximum(m[np.arange(len(true)), true], 1e-12)).sum()
    temps, bons = {}, {}
    for k in range(args.folds):
        others = [j for j in range(args.folds) if j != k]
        g, b = np.unravel_index(int(np.argmin(nll[others].sum(0))), nll.shape[1:])
        temps[k], bons[k] = float(grid[g]), float(bonuses[b])
        clfs[k].temperature, clfs[k].dp_bonus = temps[k], bons[k]
    g, b = np.unravel_index(int(np.argmin(nll.sum(0))), nll.shape[1:])
    ship_temp, ship_bonus = float(grid[g]), float(bonuses[b])
    CV_DIR.mkdir(parents=True, exist_ok=True)
    for k, c in clfs.items():
        c.meta = {"fold": str(k), "folds": str(args.folds)}
        c.save(CV_DIR / f"fold{k}.npz")
    rows, rows_hint, rows_drop, rows_plain = [], [], [], []
    for si, s in enumerate(scans):
        clf = clfs[int(fold[si])]
        r = number_scan(s, clf)
        r["fold"] = int(fold[si])
        rows.append(r)
        rows_hint.append(number_scan(s, clf, hint=True))
        rows_plain.append(number_scan(s, clf, bonus=0.0))
        codes = np.unique(s["labels"][s["labels"] > 0])
        for _ in range(2):
            drop = rng.choice(codes, size=int(rng.integers(1, 4)), replace=False)
            lab = np.where(np.isin(s["labels"], drop), 0, s["labels"])
            rows_drop.append(number_scan(s, clf, labels=lab))
        bad = [f"{t}->{r['ours'].get(t, 0)}({r['conf'].get(t, 0):.2f})" for t in r["truth"] if r["ours"].get(t) != t]
        print(f"{s['name']} fold {fold[si]} ok {r['n_ok']}/{len(r['truth'])} nc={r['numbering_confidence']:.3f} "
              f"{' '.join(bad)}", flush=True)
    S, H, D, W, P = summary(rows), summary(rows_hint), summary(rows_drop), summary(rows_width), summary(rows_plain)
    bins = np.array([0, 0.3, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.99, 1.0])
    tab = reliability(rows, bins)
    nc = np.array([r["numbering_confidence"] for r in rows])
    full = np.array([r["n_ok"] == len(r["truth"]) for r in rows])
    scan_tab = []
    for lo, hi in zip(bins[:-1], bins[1:], strict=True):
        m = (nc >= lo) & ((nc < hi) if hi < 1 else (nc <= hi))
        scan_tab.append({"lo": float(lo), "hi": float(hi), "n": int(m.sum()),
                         "conf": float(nc[m].mean()) if m.any() else float("nan"),
                         "acc": float(full[m].mean()) if m.any() else float("nan")})
    c_all = np.array([r["conf"].get(t, 0.0) for r in rows for t in r["truth"] if t in r["ours"]])
    y_all = np.array([r["ours"][t] == t for r in rows for t in r["truth"] if t in r["ours"]])
    hi90 = c_all >= 0.9
    ece = sum(b["n"] * abs(b["acc"] - b["conf"]) for b in tab if b["n"]) / max(1, len(c_all))
    png = Path(args.out).with_name("fdi_reliability.png")
    plot_reliability(tab, scan_tab, png)

    def pct(a: int, b: int) -> str:
        return f"{a}/{b} ({100 * a / max(b, 1):.2f} %)"

    lines = [
        "# Learned FDI numbering, held out by patient fold (true segmentation)",
        "",
        f"Rerun: `OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_fdi.py{' --ship' if args.ship else ''}` "
        f"({args.folds} patient folds, seed 0; {args.aug} augmented copies per scan with 1-3 teeth removed, "
        f"lengths x 0.9/1.0/1.1; MLP {args.hidden}-{args.hidden}, weight decay {args.wd}, {args.epochs} epochs; "
        f" {time.time() - t0:.0f} s on this machine).",
        "Every number below is on scans whose patient the fold's classifier never saw; the jaw is detected,",
        "not given. The width DP (whose vote enters the assignment) has constants fitted on all 120 scans, so the",
        "rows with its vote are not fully held out; 'learned alone' is. Temperatures (cross-fitted: each fold's",
        "temperature T and width-DP vote bonus b minimise the NLL of the true numbers' fdi_confidence on the",
        "other folds' held-out scans): " + ", ".join(f"fold {k} T={t:g} b={bons[k]:g}" for k, t in temps.items()) + ".",
        "",
        "| numbering | teeth right | scans fully right | Eq. 14 mean | worst | scans < 93 % | jaw |",
        "|---|---|---|---|---|---|---|",
        f"| learned, no hints | {pct(S['teeth_ok'], S['teeth'])} | {pct(S['scans_full'], S['scans'])} | "
        f"{S['eq14_mean'] * 100:.2f} % | {S['eq14_min'] * 100:.2f} % | {S['under93']} | {S['jaw_ok']}/{S['scans']} |",
        f"| learned, `missing_teeth` = the absent codes | {pct(H['teeth_ok'], H['teeth'])} | {pct(H['scans_full'], H['scans'])} | "
        f"{H['eq14_mean'] * 100:.2f} % | {H['eq14_min'] * 100:.2f} % | {H['under93']} | {H['jaw_ok']}/{H['scans']} |",
        f"| learned alone (no width-DP vote; fully held out) | {pct(P['teeth_ok'], P['teeth'])} | {pct(P['scans_full'], P['scans'])} | "
        f"{P['eq14_mean'] * 100:.2f} % | {P['eq14_min'] * 100:.2f} % | {P['under93']} | {P['jaw_ok']}/{P['scans']} |",
        f"| width DP alone (in-sample constants) | {pct(W['teeth_ok'], W['teeth'])} | {pct(W['scans_full'], W['scans'])} | "
        f"{W['eq14_mean'] * 100:.2f} % | {W['eq14_min'] * 100:.2f} % | {W['under93']} | {W['jaw_ok']}/{W['scans']} |",
        f"| learned, 1-3 random true teeth removed (2 draws per scan) | {pct(D['teeth_ok'], D['teeth'])} | "
        f"{pct(D['scans_full'], D['scans'])} | | | | {D['jaw_ok']}/{D['scans']} |",
        "",
        "With a perfect segmentation the official TIR equals the fraction of teeth right (every true",
        "tooth is matched to its own instance at distance 0).",
        "",
        "## Calibration of `fdi_confidence` (held out)",
        "",
        f"- teeth with `fdi_confidence` >= 0.9: {pct(int(y_all[hi90].sum()), int(hi90.sum()))} right "
        f"({hi90.mean() * 100:.1f} % of the teeth); below 0.9: {pct(int(y_all[~hi90].sum()), int((~hi90).sum()))} right",
        f"- expected calibration error (bins below): {ece:.4f}",
        f"- reliability diagram: `benchmarks/results/{png.name}`",
        "",
        "| fdi_confidence | teeth | mean confidence | accuracy |",
        "|---|---|---|---|",
    ]
    lines += [f"| [{b['lo']:.2f}, {b['hi']:.2f}{']' if b['hi'] >= 1 else ')'} | {b['n']} | "
              f"{b['conf']:.3f} | {b['acc']:.3f} |" for b in tab]
    lines += ["", "| numbering_confidence | scans | mean confidence | fully right |", "|---|---|---|---|"]
    lines += [f"| [{b['lo']:.2f}, {b['hi']:.2f}{']' if b['hi'] >= 1 else ')'} | {b['n']} | "
              f"{b['conf']:.3f} | {b['acc']:.3f} |" for b in scan_tab]
    lines += ["", "## Scans not fully right (no hints)", "",
              "| scan | fold | Eq. 14 | numbering_confidence | annotated → ours (fdi_confidence) |", "|---|---|---|---|---|"]
    for r in rows:
        diff = [f"{t}→{r['ours'].get(t, 0) or '–'} ({r['conf'].get(t, 0):.2f})" for t in r["truth"] if r["ours"].get(t) != t]
        if diff:
            lines.append(f"| {r['name']} | {r['fold']} | {r['accuracy'] * 100:.1f} % | {r['numbering_confidence']:.3f} | {', '.join(diff)} |")
    if args.ship:
        x, y = samples(recs, scales)
        clf = train_mlp(x, y, epochs=args.epochs, seed=0, hidden=args.hidden, wd=args.wd)
        clf.temperature, clf.dp_bonus = ship_temp, ship_bonus
        clf.meta = {"scans": str(len(scans)), "aug": str(args.aug), "epochs": str(args.epochs),
                    "hidden": f"{args.hidden},{args.hidden}", "weight_decay": str(args.wd),
                    "scales": "0.9,1.0,1.1", "seed": "0",
                    "recipe": "benchmarks/bench_fdi.py --ship (toothseg.training.fdi_train)"}
        clf.save(ROOT / "models" / "toothseg_fdi.npz")
        lines += ["", f"Shipped `models/toothseg_fdi.npz`: trained on all {len(scans)} scans, temperature "
                  f"{clf.temperature:g}, width-DP bonus {clf.dp_bonus:g} (the NLL-best on all folds' held-out scans)."]
    Path(args.out).write_text("\n".join(lines) + "\n")
    Path(args.out).with_name("fdi_cv.json").write_text(
        json.dumps({"rows": rows, "hint": rows_hint, "width": rows_width, "plain": rows_plain}, default=str)
    )
    print("\n".join(lines[:16]))


if __name__ == "__main__":
    main()
