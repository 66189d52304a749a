"""Why does the interactive partition miss a tooth?  Per tooth, every candidate and the pick.

Issue 17.

For every tooth of the scans (simulated clicks at its gaps), the partition is run with
the shipped parameters and each judged candidate is recorded with its true vertex IoU,
its checks and the solve it came from; the answer's IoU, its timings and the failure
class:

* ``ok``: IoU >= 0.8;
* ``error``: no loop / refused clicks;
* ``pick``: a judged candidate had IoU >= 0.8 but another was returned (vote or checks);
* ``small`` / ``large``: every candidate was too small (over half of the true tooth
  missed) / too large (over half as much again wrongly taken);
* ``other``: none of those.

    .venv/bin/python benchmarks/diagnose_partition.py /tmp/diag.json [--part 0 --of 1] [--limit 0]
    .venv/bin/python benchmarks/diagnose_partition.py --report /tmp/diag.json [more.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from collections import Counter
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "iosseg-train"


def classify(row: dict) -> str:
    """The failure class of one tooth row (see the module docstring)."""
    if "error" in row:
        return "error"
    if row["iou"] >= 0.8:
        return "ok"
    cs = row["cands"]
    if any(c["iou"] >= 0.8 for c in cs):
        return "pick"
    if cs and all(c["recall"] < 0.5 for c in cs):
        return "small"
    if cs and all(c["extra"] > 0.5 for c in cs):
        return "large"
    best = max(cs, key=lambda c: c["iou"]) if cs else None
    if best is not None and best["recall"] < 0.8:
        return "small"
    if best is not None and best["extra"] > 0.25:
        return "large"
    return "other"


def collect(
    out: Path, part: int, of: int, limit: int, sets: list[str], teeth: Path | None = None
) -> None:
    from toothseg.eval.click_simulation import simulated_clicks
    from toothseg.interactive.partition import PartitionParams, partition_tooth, prepare_partition
    from toothseg.io.mesh_io import load_mesh

    names = sorted(p.stem for p in DATA.glob("*.ply"))[part::of]
    if limit:
        names = names[:limit]
    only = None
    if teeth is not None:
        only = {ln.strip() for ln in teeth.read_text().splitlines() if ln.strip()}
        names = [nm for nm in names if any(o.startswith(nm + "/") for o in only)]
    over = {kv.split("=")[0]: float(kv.split("=")[1]) for kv in sets}
    prm = dataclasses.replace(PartitionParams(), **over)
    rows = []
    for nm in names:
        truth = json.loads((DATA / f"{nm}.json").read_text())
        mesh = load_mesh(DATA / f"{nm}.ply")
        v, f = mesh.vertices, mesh.faces
        lab = np.asarray(truth["labels"])
        ctx = prepare_partition(mesh)
        ctx.warm(prm.f_s, prm.f_l, prm.lam)
        vm = ctx.vertex_map
        for tooth in sorted(set(lab[lab > 0].tolist())):
            pts = simulated_clicks(v, f, lab, tooth)
            if pts is None or (only is not None and f"{nm}/{tooth}" not in only):
                continue
            tv = np.zeros(len(ctx.vertices), bool)
            tv[vm >= 0] = lab[vm[vm >= 0]] == tooth
            row: dict = {"scan": nm, "tooth": int(tooth), "cands": []}
            t0 = time.perf_counter()
            try:
                p = partition_tooth(ctx, pts, params=prm)
            except ValueError as exc:
                row["error"] = str(exc)[:100]
                row["iou"] = 0.0
                rows.append(row)
                continue
            row["ms"] = (time.perf_counter() - t0) * 1e3
            row["timings"] = p.timings_ms
            region = p.work_field["ids"]
            pm = p.work_member
            row["iou"] = float((pm & tv).sum() / max((pm | tv).sum(), 1))
            row["confidence"] = p.confidence
            row["failed"] = p.checks_failed
            row["attempts"] = p.work_field["attempts"]
            row["truth_in_region"] = float(tv[region].sum() / max(tv.sum(), 1))
            for level, vote, mem, feat, failed, att in p.work_field["candidates"]:
                mw = np.zeros(len(ctx.vertices), bool)
                mw[region[mem]] = True
                d = {
                    k: (float(x) if np.isfinite(x) else 99.0)
                    for k, x in dataclasses.asdict(feat).items()
                    if isinstance(x, float)
                }
                inter = float((mw & tv).sum())
                row["cands"].append(
                    dict(
                        level=level,
                        vote=vote,
                        att=att,
                        failed=failed,
                        iou=inter / max((mw | tv).sum(), 1),
                        recall=inter / max(tv.sum(), 1),
                        extra=float((mw & ~tv).sum()) / max(tv.sum(), 1),
                        chosen=bool((mw == pm).all()),
                        **d,
                    )
                )
            rows.append(row)
        print(nm, flush=True)
        out.write_text(json.dumps(rows))


def report(paths: list[Path]) -> None:
    rows = [r for p in paths for r in json.loads(p.read_text())]
    cls = [classify(r) for r in rows]
    print("teeth", len(rows), Counter(cls))
    pos = Counter((c, r["tooth"] % 10) for c, r in zip(cls, rows, strict=True) if c != "ok")
    for c in ("error", "pick", "small", "large", "other"):
        print(c, [pos.get((c, k), 0) for k in range(1, 9)])
    ms = np.array([r["ms"] for r in rows if "ms" in r])
    if ms.size:
        print(f"ms p50 {np.percentile(ms, 50):.1f} p95 {np.percentile(ms, 95):.1f}")
        keys = sorted({k for r in rows if "timings" in r for k in r["timings"]})
        for k in keys:
            t = np.array([r["timings"].get(k, 0.0) for r in rows if "timings" in r])
            print(f"  {k}: mean {t.mean():.1f} p95 {np.percentile(t, 95):.1f}")
    for c, r in zip(cls, rows, strict=True):
        if c in ("ok",):
            continue
        best = max(r["cands"], key=lambda x: x["iou"]) if r.get("cands") else {}
        ch = [x for x in r.get("cands", []) if x["chosen"]]
        chs = ch[0] if ch else {}
        print(
            f"{r['scan']}/{r['tooth']} {c} iou {r['iou']:.3f} conf "
            f"{r.get('confidence')} failed {r.get('failed')} "
            f"| chosen att {chs.get('att')} lvl {chs.get('level')} rec {chs.get('recall', 0):.2f} "
            f"ext {chs.get('extra', 0):.2f} | best iou {best.get('iou', 0):.3f} att "
            f"{best.get('att')} "
            f"lvl {best.get('level')} failed {best.get('failed')} rec {best.get('recall', 0):.2f} "
            f"| n {len(r.get('cands', []))} region {r.get('truth_in_region', 0):.2f}"
        )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("paths", nargs="+", type=Path)
    ap.add_argument("--report", action="store_true")
    ap.add_argument("--part", type=int, default=0)
    ap.add_argument("--of", type=int, default=1)
    ap.add_argument("--limit", type=int, default=0)
    ap.add_argument(
        "--teeth", type=Path, default=None, help="only these teeth (lines 'scan/tooth')"
    )
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE")
    a = ap.parse_args()
    if a.report:
        report(a.paths)
    else:
        collect(a.paths[0], a.part, a.of, a.limit, a.set, a.teeth)


if __name__ == "__main__":
    main()
