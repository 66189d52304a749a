"""Fit the partition checks' limits (``toothseg.interactive.checks.LIMITS``) by patient fold.

Issue 17.

``collect`` partitions every tooth of the 120 scans with simulated clicks and limits
no candidate can pass, so every candidate (first solve, wider snap, second solve) is
measured (extent, rim, area per width, depth, ridge) with its true vertex IoU.
``fit`` picks the limits by coordinate descent on a grid (fewest gross misses, IoU <
0.8, then the highest mean IoU) on four patient folds
(:func:`toothseg.training.cv.patient_folds`, 5 folds, seed 0) and scores them on the
fifth, for each fold; then on all scans (the shipped limits).

    .venv/bin/python benchmarks/fit_partition_checks.py collect /tmp/cands.json [--part 0 --of 2]
    .venv/bin/python benchmarks/fit_partition_checks.py fit /tmp/cands.json [more.json]
        [--keys extent,rim,area,depth]
        [--slack]
    .venv/bin/python benchmarks/fit_partition_checks.py rank /tmp/cands.json [more.json]
        [--threshold 0.9]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "iosseg-train"
NEVER = {k: (1e9, -1e9) for k in ("extent", "rim", "area", "depth", "ridge", "auto")}
GRID = {
    "extent": ([0, 0.6, 0.7, 0.75, 0.8, 0.85, 0.9], [1.2, 1.3, 1.4, 1.5, 1.7, 999]),
    "rim": ([0.0], [0.5, 0.8, 1.0, 1.3, 1.6, 2.0, 3.0, 999]),
    "area": ([0, 10, 12, 14, 15, 16, 17, 18, 19, 20], [28, 32, 36, 40, 999]),
    "depth": ([0, 3, 4, 5, 6, 7, 8], [10, 12, 14, 999]),
    "ridge": ([0.0], [0.05, 0.1, 0.15, 0.2, 0.3, 0.5, 999]),
    "slack": ([0.0, 0.02, 0.05, 0.1, 0.15, 0.2, 0.3], [0.0]),
}


def collect(out: Path, part: int, of: int) -> None:
    from toothseg.eval.click_simulation import simulated_clicks
    from toothseg.interactive.partition import PartitionParams, partition_tooth, prepare_partition
    from toothseg.io.mesh_io import load_mesh

    names = sorted(p.stem for p in DATA.glob("*.ply"))[part::of]
    prm = PartitionParams(limits=NEVER)
    rows = []
    for nm in names:
        truth = json.loads((DATA / f"{nm}.json").read_text())
        mesh = load_mesh(DATA / f"{nm}.ply")
        v, f = mesh.vertices, mesh.faces
        lab = np.asarray(truth["labels"])
        ctx = prepare_partition(mesh)
        vm = ctx.vertex_map
        for tooth in sorted(set(lab[lab > 0].tolist())):
            pts = simulated_clicks(v, f, lab, tooth)
            if pts is None:
                continue
            tv = np.zeros(len(ctx.vertices), bool)
            tv[vm >= 0] = lab[vm[vm >= 0]] == tooth
            row = {"scan": nm, "tooth": tooth, "cands": []}
            try:
                p = partition_tooth(ctx, pts, params=prm)
            except ValueError as exc:
                row["error"] = str(exc)[:80]
                rows.append(row)
                continue
            region = p.work_field["ids"]
            for level, vote, mem, feat, _failed, att in p.work_field["candidates"]:
                mw = np.zeros(len(ctx.vertices), bool)
                mw[region[mem]] = True
                d = {
                    k: (float(x) if np.isfinite(x) else 99.0)
                    for k, x in dataclasses.asdict(feat).items()
                    if isinstance(x, float)
                }
                row["cands"].append(
                    dict(
                        level=level,
                        vote=vote,
                        att=att,
                        iou=float((mw & tv).sum() / max((mw | tv).sum(), 1)),
                        **d,
                    )
                )
            rows.append(row)
        print(nm, flush=True)
    out.write_text(json.dumps(rows))


def _select(t, lim, keys):
    """IoU of the candidate the shipped rule returns, and whether it passed.

    Of the passing candidates (first solve first), the largest (``area_mm2``) whose vote
    is within ``lim["slack"]`` of the best vote (0: the best vote, issue 5's rule).
    """
    if t is None:
        return 0.0, False
    fail = np.zeros(len(t["vote"]), int)
    for k in keys:
        lo, hi = lim[k]
        fail += ~((t[k] >= lo) & (t[k] <= hi))
    slack = lim.get("slack", (0.0, 0.0))[0]
    for pool in (t["att"] == 1, np.ones(len(fail), bool)):
        ok = pool & (fail == 0)
        if ok.any():
            near = ok & (t["vote"] >= t["vote"][ok].max() - slack)
            idx = np.flatnonzero(near)
            return t["iou"][idx[np.argmax(t["area_mm2"][idx])]], True
    return t["iou"][np.argmax(-fail * 1000 + t["vote"])], False


def fit(paths: list[Path], keys: tuple[str, ...], slack: bool = False) -> None:
    from toothseg.training.cv import patient_folds

    rows = [r for p in paths for r in json.loads(p.read_text())]
    T = []
    for r in rows:
        cs = r.get("cands") or []
        T.append(
            None
            if not cs
            else {
                "att": np.array([c["att"] for c in cs]),
                "vote": np.array([c["vote"] for c in cs]),
                "iou": np.array([c["iou"] for c in cs]),
                "area_mm2": np.array([c["area_mm2"] for c in cs]),
                **{k: np.array([c[k] for c in cs]) for k in GRID if k != "slack"},
            }
        )
    fold = patient_folds([r["scan"].split("_")[0] for r in rows], 5, 0)
    base = {k: (0.0, 999.0) for k in GRID}
    base["slack"] = (0.0, 0.0)

    def evaluate(lim, idx):
        res = [_select(T[i], lim, keys) for i in idx]
        return np.array([x[0] for x in res]), np.array([x[1] for x in res])

    def objective(lim, idx):
        iou, _ = evaluate(lim, idx)
        return (iou < 0.8).sum() - 50.0 * iou.mean()

    def descend(idx):
        lim, best = dict(base), objective(base, idx)
        for _ in range(3):
            changed = False
            for k in (*keys, "slack") if slack else keys:
                for lo in GRID[k][0]:
                    for hi in GRID[k][1]:
                        trial = dict(lim)
                        trial[k] = (lo, hi)
                        o = objective(trial, idx)
                        if o < best - 1e-9:
                            best, lim, changed = o, trial, True
            if not changed:
                break
        return lim

    def line(name, iou, passed):
        print(
            f"| {name} | {len(iou)} | {(iou < 0.8).sum()} "
            f"({100 * (iou < 0.8).mean():.2f} %) | {iou.mean():.4f} "
            f"| {(~passed).sum()} | {((iou < 0.8) & passed).sum()} |"
        )

    print("| set | teeth | gross (IoU < 0.8) | mean IoU | flagged | gross not flagged |")
    print("|---|---|---|---|---|---|")
    allidx = np.arange(len(T))
    first = np.array(
        [
            0.0 if t is None else t["iou"][t["att"] == 1][np.argmax(t["vote"][t["att"] == 1])]
            for t in T
        ]
    )
    line("no checks (best vote, first solve)", first, np.ones(len(T), bool))
    line(
        "oracle: best candidate there is",
        np.array([0.0 if t is None else t["iou"].max() for t in T]),
        np.ones(len(T), bool),
    )
    held, hp = np.zeros(len(T)), np.zeros(len(T), bool)
    fitted = []
    for k in range(5):
        te = allidx[fold == k]
        lim = descend(allidx[fold != k])
        fitted.append(lim)
        held[te], hp[te] = evaluate(lim, te)
        line(f"fold {k} held out", held[te], hp[te])
    line("all folds held out", held, hp)
    lim = descend(allidx)
    line("fit on all (shipped), in sample", *evaluate(lim, allidx))
    for k, f in enumerate(fitted):
        print(f"fold {k} limits:", {kk: f[kk] for kk in (*keys, "slack")})
    print("all:", {kk: lim[kk] for kk in (*keys, "slack")})


def rank(paths: list[Path], threshold: float) -> None:
    """Fit :data:`toothseg.interactive.checks.RANK_WEIGHTS` by patient fold and on all scans.

    The true IoU of every candidate is fitted by least squares on
    :func:`~toothseg.interactive.checks.rank_features`; a tooth's answer is its first
    solve's best predicted candidate when that predicts ``threshold`` or more, else the
    best predicted of all its candidates (what ``partition_tooth`` does with
    ``rank_second=threshold``).
    """
    from toothseg.interactive.checks import rank_features
    from toothseg.training.cv import patient_folds

    rows = [r for p in paths for r in json.loads(p.read_text())]
    X, Y, A = [], [], []
    for r in rows:
        cs = r.get("cands") or []
        if not cs:
            X.append(None), Y.append(None), A.append(None)
            continue
        spans = [c["area_mm2"] / c["area"] for c in cs if c["area"] > 0]
        span = float(np.median(spans)) if spans else 0.0
        g = {
            k: np.array([c[k] for c in cs])
            for k in ("vote", "level", "att", "extent", "rim", "area", "depth", "ridge")
        }
        X.append(
            rank_features(
                g["vote"],
                g["level"],
                g["att"],
                g["extent"],
                g["rim"],
                g["area"],
                g["depth"],
                g["ridge"],
                np.full(len(cs), span),
            )
        )
        Y.append(np.array([c["iou"] for c in cs]))
        A.append(g["att"])
    fold = patient_folds([r["scan"].split("_")[0] for r in rows], 5, 0)

    def fitw(idx):
        xs = np.concatenate([X[i] for i in idx if X[i] is not None])
        ys = np.concatenate([Y[i] for i in idx if X[i] is not None])
        return np.linalg.solve(xs.T @ xs + 1e-3 * np.eye(xs.shape[1]), xs.T @ ys)

    def answer(i, w):
        if X[i] is None:
            return 0.0, False
        p = X[i] @ w
        a1 = A[i] == 1
        if a1.any() and p[a1].max() >= threshold:
            return float(Y[i][np.flatnonzero(a1)[np.argmax(p[a1])]]), False
        return float(Y[i][np.argmax(p)]), True

    allidx = np.arange(len(rows))
    held, second = np.zeros(len(rows)), np.zeros(len(rows), bool)
    print("| set | teeth | gross (IoU < 0.8) | mean IoU | second solve |")
    print("|---|---|---|---|---|")
    for k in range(5):
        w = fitw(allidx[fold != k])
        for i in allidx[fold == k]:
            held[i], second[i] = answer(i, w)
        m = fold == k
        print(
            f"| fold {k} held out | {m.sum()} | {(held[m] < 0.8).sum()} "
            f"({100 * (held[m] < 0.8).mean():.2f} %) "
            f"| {held[m].mean():.4f} | {100 * second[m].mean():.1f} % |"
        )
    print(
        f"| all folds held out | {len(rows)} | {(held < 0.8).sum()} "
        f"({100 * (held < 0.8).mean():.2f} %) | {held.mean():.4f} | {100 * second.mean():.1f} % |"
    )
    w = fitw(allidx)
    ins = np.array([answer(i, w)[0] for i in allidx])
    print(
        f"| fit on all (shipped), in sample | {len(rows)} | {(ins < 0.8).sum()} "
        f"({100 * (ins < 0.8).mean():.2f} %) | {ins.mean():.4f} | |"
    )
    print("RANK_WEIGHTS =", np.round(w, 4).tolist())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("step", choices=["collect", "fit", "rank"])
    ap.add_argument("paths", nargs="+", type=Path)
    ap.add_argument("--part", type=int, default=0)
    ap.add_argument("--of", type=int, default=1)
    ap.add_argument("--keys", default="extent,rim,area,depth")
    ap.add_argument(
        "--threshold",
        type=float,
        default=0.9,
        help="rank: the first solve's best must predict this",
    )
    ap.add_argument(
        "--slack",
        action="store_true",
        help="also fit the vote slack (the largest passing candidate within it of the best vote)",
    )
    a = ap.parse_args()
    if a.step == "collect":
        collect(a.paths[0], a.part, a.of)
    elif a.step == "rank":
        rank(a.paths, a.threshold)
    else:
        fit(a.paths, tuple(a.keys.split(",")), a.slack)


if __name__ == "__main__":
    main()
