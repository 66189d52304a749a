"""Issue 13 bars for ``toothseg ct`` (not a test).

Usage::

    nice -n 10 .venv/bin/python benchmarks/bench_ct.py [--quick] [--out benchmarks/results/ct.md]
    nice -n 10 .venv/bin/python benchmarks/bench_ct.py --speed-only

Parts:

1. Own phantoms with per-tooth truth (both jaws, touching crowns, closed mouth, fillings with
   streaks): per-tooth Dice, teeth found, merged pairs, root length error, FDI accuracy,
   closed/manifold meshes. Phantoms differ in voxel size (iso 0.3 mm; anisotropic
   0.25x0.4x0.5 mm with head pose and an oblique grid and missing teeth).
2. Phantoms on the two real label maps of ``../shared/data/ct-masks`` (skipped when absent):
   union Dice of the predicted teeth against the tooth labels.
3. Smoothing: volume change of Laplacian and Taubin smoothing (10 iterations) on phantom teeth.
4. Speed: a 400x400x300 phantom at 0.3 mm read from NIfTI and reconstructed in a child
   process: wall time and peak resident memory (ru_maxrss of the child).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("TOOTHSEG_SHARED", ROOT.parent / "shared")) / "data" / "ct-masks"


CACHE = Path(os.environ.get("TOOTHSEG_BENCH_CACHE", tempfile.gettempdir())) / "toothseg_bench_ct"


def cached_phantom(name: str, kw: dict, make):
    """Phantoms take minutes to build on 2 cores: keep them between runs (pickle in /tmp)."""
    import hashlib
    import pickle

    CACHE.mkdir(exist_ok=True)
    key = hashlib.sha1(
        repr((name, sorted((k, repr(v)) for k, v in kw.items()))).encode()
    ).hexdigest()[:12]
    path = CACHE / f"{key}.pkl"
    if path.exists():
        with open(path, "rb") as fh:
            return pickle.load(fh)
    ph = make(**kw)
    with open(path, "wb") as fh:
        pickle.dump(ph, fh)
    return ph


def own_phantoms(quick: bool, stress: bool = False) -> tuple[list[dict], list[dict]]:
    from toothseg.ct.evaluate import score_phantom
    from toothseg.ct.phantom import make_phantom, rotation
    from toothseg.ct.pipeline import CTSettings, reconstruct
    from toothseg.ct.surface import self_intersections

    cases = [
        (
            "A iso 0.3 mm, fillings 16 36 26",
            dict(spacing=(0.3, 0.3, 0.3), fillings=(16, 36, 26), seed=0),
        ),
        (
            "B 0.25x0.4x0.5 mm, pose (6,-4,3) deg, oblique grid, missing 15 26 32, filling 46",
            dict(
                spacing=(0.25, 0.4, 0.5),
                pose=(6.0, -4.0, 3.0),
                grid_rotation=rotation(0, 12, 0),
                missing=(15, 26, 32),
                fillings=(46,),
                seed=1,
                noise_hu=80.0,
            ),
        ),
    ]
    if not quick:
        cases.append(
            (
                "C iso 0.4 mm, missing 18 28 38 48 11",
                dict(spacing=(0.4, 0.4, 0.4), missing=(18, 28, 38, 48, 11), seed=2),
            )
        )
    if stress:
        # broad contacts: crowns overlap 0.8 mm (about 4 % of a molar's half width), 0.4 mm voxels
        cases.append(
            (
                "D stress: broad contacts 0.8 mm, iso 0.4 mm",
                dict(spacing=(0.4, 0.4, 0.4), contact_mm=0.8, seed=3),
            )
        )
    rows = []
    smoothing_rows: list[dict] = []
    for name, kw in cases:
        t = time.perf_counter()
        ph = cached_phantom(name, kw, make_phantom)
        gen = time.perf_counter() - t
        for ls in ("slices", "gac", "none") if "A iso" in name else ("slices", "none"):
            t = time.perf_counter()
            res = reconstruct(ph.volume, settings=CTSettings(level_set=ls))
            el = time.perf_counter() - t
            sc = score_phantom(res, ph)
            per = sc.pop("per_tooth")
            errs = [
                r.get("root_length_error_mm") for r in per.values() if "root_length_error_mm" in r
            ]
            rows.append(
                {
                    "case": name,
                    "level_set": ls,
                    "shape": list(ph.volume.shape),
                    "gen_s": round(gen, 1),
                    "seconds": round(el, 1),
                    **{k: v for k, v in sc.items() if k != "merged_pairs"},
                    "merged_pairs": sc["merged_pairs"],
                    "root_length_bias_mm": float(np.mean(errs)) if errs else float("nan"),
                    "root_within_0.5mm": float(np.mean(np.abs(errs) <= 0.5))
                    if errs
                    else float("nan"),
                    "all_watertight": all(t.watertight and t.manifold for t in res.teeth),
                    "self_intersecting_pairs": sum(
                        self_intersections(t.vertices, t.faces) for t in res.teeth
                    ),
                    "worst": sorted(((round(r["dice"], 3), c) for c, r in per.items()))[:3],
                    "threshold_hu": res.threshold_hu,
                }
            )
            print(json.dumps(rows[-1]), flush=True)
            if ls == "slices" and "A iso" in name:
                smoothing_rows = smoothing_volume_change(ph, res)
    return rows, smoothing_rows


def smoothing_volume_change(ph, res) -> list[dict]:
    """Volume of 5 teeth: truth voxels, raw marching cubes, Laplacian and Taubin (10 it.)."""
    from scipy import ndimage as ndi

    from toothseg.ct import pipeline, surface
    from toothseg.ct.pipeline import CTSettings

    vox = float(np.prod(ph.volume.spacing))
    sm = ndi.gaussian_filter(ph.volume.data, 0.25 / ph.volume.spacing)
    crop = tuple(slice(o, o + s) for o, s in zip(res.offset, res.labels.shape, strict=True))
    smc = sm[crop]
    out = []
    for t in sorted(res.teeth, key=lambda t: t.fdi)[::6]:
        sl = tuple(
            slice(max(s.start - 2, 0), s.stop + 2)
            for s in ndi.find_objects((res.labels == t.label).astype(np.int32))[0]
        )
        v, f, _ = pipeline._tooth_mesh(
            smc,
            res.labels,
            t.label,
            sl,
            res.threshold_hu,
            res.affine,
            res.offset,
            CTSettings(smoothing="none", target_faces=0),
        )
        raw = surface.signed_volume(v, f)
        lap = surface.signed_volume(surface.laplacian_smooth(v, f, 10), f)
        tau = surface.signed_volume(surface.taubin_smooth(v, f, 10), f)
        out.append(
            {
                "fdi": t.fdi,
                "truth_mm3": float((ph.labels == t.fdi).sum() * vox),
                "raw_mm3": raw,
                "laplacian_change_pct": 100 * (lap - raw) / raw,
                "taubin_change_pct": 100 * (tau - raw) / raw,
            }
        )
        print(json.dumps(out[-1]), flush=True)
    return out


def load_label_map(path: Path, classes: dict[int, str]) -> tuple[np.ndarray, np.ndarray]:
    """A label map (int16) and its affine, cropped to its teeth + 12 mm."""
    import nibabel as nib

    img = nib.load(str(path))
    lab = np.asarray(img.dataobj).astype(np.int16)
    aff = img.affine.copy()
    teeth = np.isin(lab, [k for k, v in classes.items() if v == "tooth"])
    idx = np.argwhere(teeth)
    sp = np.linalg.norm(aff[:3, :3], axis=0)
    pad = np.ceil(12.0 / sp).astype(int)
    lo = np.maximum(idx.min(0) - pad, 0)
    hi = np.minimum(idx.max(0) + pad + 1, lab.shape)
    lab = lab[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
    aff[:3, 3] = aff[:3, :3] @ lo + aff[:3, 3]
    return lab, aff


def label_map_phantoms() -> list[dict]:
    from toothseg.ct.evaluate import dice
    from toothseg.ct.label_phantom import phantom_from_label_map
    from toothseg.ct.pipeline import reconstruct

    rows = []
    cases = [
        (
            "PostDentalSurgery_Segmentation.nii.gz",
            {1: "bone", 2: "bone", 3: "tooth", 4: "tooth", 5: "canal"},
        ),
        ("DBT1_0002.nii.gz", {1: "tooth"}),
    ]
    for fname, classes in cases:
        path = SHARED / fname
        if not path.exists():
            rows.append({"case": fname, "skipped": f"{path} absent"})
            continue
        lab, aff = load_label_map(path, classes)
        sp = np.linalg.norm(aff[:3, :3], axis=0)
        vol, truth = phantom_from_label_map(lab, aff, classes, seed=0)
        t = time.perf_counter()
        res = reconstruct(vol)
        el = time.perf_counter() - t
        pred = res.fdi_volume() > 0
        rows.append(
            {
                "case": fname,
                "shape": list(lab.shape),
                "spacing": sp.round(3).tolist(),
                "union_dice": dice(truth, pred),
                "teeth_found": len(res.teeth),
                "seconds": round(el, 1),
                "threshold_hu": res.threshold_hu,
                "all_watertight": all(t.watertight and t.manifold for t in res.teeth),
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    return rows


CHILD = """
import json, resource, sys, time
t = time.perf_counter()
from toothseg.ct.pipeline import reconstruct
res = reconstruct(sys.argv[1])
el = time.perf_counter() - t
ru = resource.getrusage(resource.RUSAGE_SELF)
print(json.dumps({"seconds": el, "cpu_seconds": ru.ru_utime + ru.ru_stime,
                  "peak_rss_mb": ru.ru_maxrss / 1024,
                  "teeth": len(res.teeth), "timings_ms": res.timings_ms}))
"""


def speed() -> dict:
    from toothseg.ct.phantom import make_phantom
    from toothseg.io.volume import write_nifti

    t = time.perf_counter()
    ph = cached_phantom(
        "speed",
        {"shape": (400, 400, 300)},
        lambda **k: make_phantom(spacing=(0.3, 0.3, 0.3), fillings=(16, 26), seed=4, **k),
    )
    gen = time.perf_counter() - t
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "big.nii.gz"
        write_nifti(ph.volume, p)
        del ph
        load_before = os.getloadavg()
        out = subprocess.run(
            [sys.executable, "-c", CHILD, str(p)], capture_output=True, text=True, check=True
        )
    row = json.loads(out.stdout.strip().splitlines()[-1])
    row.update(
        {
            "shape": [400, 400, 300],
            "spacing_mm": 0.3,
            "gen_s": round(gen, 1),
            "cpus": os.cpu_count(),
            "sched_affinity": len(os.sched_getaffinity(0)),
            "load_avg_before": load_before,
            "load_avg_after": os.getloadavg(),
        }
    )
    print(json.dumps(row), flush=True)
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="two own phantoms instead of three")
    ap.add_argument("--speed-only", action="store_true")
    ap.add_argument("--stress", action="store_true", help="add phantom D (broad contacts)")
    ap.add_argument(
        "--own-only", action="store_true", help="own phantoms only (no label maps, no speed)"
    )
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "ct_raw.json"))
    args = ap.parse_args(argv)
    result: dict = {}
    if not args.speed_only:
        result["own"], result["smoothing"] = own_phantoms(args.quick, args.stress)
        if not args.own_only:
            result["label_maps"] = label_map_phantoms()
    if not args.own_only:
        result["speed"] = speed()
    result["rusage_self_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    Path(args.out).write_text(json.dumps(result, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
