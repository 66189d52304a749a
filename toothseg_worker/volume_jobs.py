"""The jobs of a CT volume, run by :func:`toothseg_worker.runner.run_job`: ``kind: ct``
(:func:`run_ct`, ``POST /v1/ct``) and ``kind: reconstruction`` (:func:`run_reconstruction`,
``POST /v1/reconstructions``).  Each returns the job's final fields (``state: succeeded``,
``result``, ``timings_ms``, ...); a library error propagates and fails the job with its
problem document."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from toothseg_jobs.settings import ServiceSettings
from toothseg_jobs.storage import Storage
from toothseg_jobs.store.base import Job


def run_ct(
    job: Job,
    storage: Storage,
    settings: ServiceSettings,
    progress: Callable[[str, float], None],
) -> dict[str, Any]:
    """The reconstruction of a ``kind: ct`` job (``POST /v1/ct``): every tooth of the uploaded
    volume as its own closed mesh (:func:`toothseg.ct.pipeline.reconstruct`, what ``toothseg
    ct`` runs), written as ``result.glb`` (one node ``tooth_NN`` per tooth) and ``result.json``."""
    from toothseg import __version__
    from toothseg.ct.pipeline import CTSettings, reconstruct

    jid = job["id"]
    threshold = job.get("threshold_hu")
    cfg = CTSettings(
        threshold_hu=None if threshold is None else float(threshold),
        max_voxels=settings.max_volume_voxels,
    )
    res = reconstruct(
        storage.root / job["scan_file"], jaw=job.get("jaw", "both"), settings=cfg, progress=progress
    )
    t0 = time.perf_counter()
    files = {}
    for fmt in job.get("formats") or ["json", "glb"]:
        data = res.to_json_bytes() if fmt == "json" else res.to_glb_bytes()
        sha = storage.write_atomic(storage.result_path(jid, fmt), data)
        files[fmt] = {"bytes": len(data), "sha256": sha}
    timings = {k: round(float(v), 3) for k, v in res.timings_ms.items()}
    timings["export"] = round((time.perf_counter() - t0) * 1e3, 3)
    teeth = sorted(res.teeth, key=lambda t: t.fdi)
    return {
        "state": "succeeded",
        "input": {
            **(job.get("input") or {}),
            "shape": [int(s) for s in res.shape],
            "n_voxels": int(res.shape[0]) * int(res.shape[1]) * int(res.shape[2]),
        },
        "result": {
            "jaw": job.get("jaw", "both"),
            "n_teeth": len(teeth),
            "fdi": [int(t.fdi) for t in teeth],
            "threshold_hu": round(float(res.threshold_hu), 2),
            "spacing": [round(float(s), 6) for s in res.spacing],
            "frame": "RAS",
            "watertight": all(t.watertight for t in teeth),
            "version": __version__,
            "files": files,
        },
        "timings_ms": timings,
    }


def run_reconstruction(
    job: Job,
    storage: Storage,
    settings: ServiceSettings,
    progress: Callable[[str, float], None],
) -> dict[str, Any]:
    """The complete teeth of a ``kind: reconstruction`` job (``POST /v1/reconstructions``):
    :func:`toothseg.ct.complete.complete_teeth` (what ``toothseg reconstruct`` runs) on the
    volume and the optical scan, written as ``result.glb`` (nodes ``tooth_NN`` and ``gum``),
    ``result.json`` and ``result.stl.zip`` in the optical scan's frame.  A failed inlier
    test, a CT without teeth or a scan of the other jaw raise the library's error (the job
    fails with its problem)."""
    import numpy as np

    from toothseg import __version__
    from toothseg.ct.complete import complete_teeth
    from toothseg.ct.pipeline import CTSettings
    from toothseg.io.mesh_io import load_mesh

    jid = job["id"]
    optical = job.get("optical") or {}
    scan = load_mesh(
        str(storage.root / job["optical_file"]),
        file_type=optical.get("format"),
        max_faces=settings.max_faces,
    )
    pairs = job.get("landmarks")
    landmarks = None
    if pairs:
        landmarks = (
            np.array([p["ct"] for p in pairs], np.float64),
            np.array([p["optical"] for p in pairs], np.float64),
        )
    jaw = job.get("jaw", "auto")
    res = complete_teeth(
        storage.root / job["scan_file"],
        scan,
        jaw=None if jaw == "auto" else jaw,
        landmarks=landmarks,
        settings=CTSettings(max_voxels=settings.max_volume_voxels),
        progress=progress,
    )
    t0 = time.perf_counter()
    writers = {
        "json": res.to_json_bytes,
        "glb": res.to_glb_bytes,
        "stl-zip": res.to_stl_zip_bytes,
    }
    files = {}
    for fmt in job.get("formats") or list(writers):
        data = writers[fmt]()
        sha = storage.write_atomic(storage.result_path(jid, fmt), data)
        files[fmt] = {"bytes": len(data), "sha256": sha}
    timings = {k: round(float(v), 3) for k, v in res.timings_ms.items()}
    timings["export"] = round((time.perf_counter() - t0) * 1e3, 3)
    teeth = sorted(res.teeth, key=lambda t: t.fdi)
    done: dict[str, Any] = {
        "state": "succeeded",
        "optical": {**optical, "n_vertices": int(scan.n_vertices), "n_faces": int(scan.n_faces)},
        "result": {
            "jaw": res.jaw,
            "n_teeth": len(teeth),
            "fdi": [int(t.fdi) for t in teeth],
            "registration": res.registration.to_dict(),
            "frame": "optical",
            "watertight": all(t.watertight for t in teeth),
            "version": __version__,
            "files": files,
        },
        "timings_ms": timings,
    }
    if res.ct is not None:
        shape = [int(s) for s in res.ct.shape]
        done["input"] = {
            **(job.get("input") or {}),
            "shape": shape,
            "n_voxels": shape[0] * shape[1] * shape[2],
        }
    return done
