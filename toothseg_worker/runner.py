"""Run one job; the same code in both modes.

A job of ``kind`` ``"segment"`` (the default) goes through :func:`toothseg.auto.pipeline.segment`
and writes the result files; a ``"mesh"`` job pre-computes the interactive partition
(:func:`toothseg.interactive.context.prepare_partition`) and writes its context file; a
``"ct"`` job reconstructs the teeth of a CT volume (:func:`toothseg.ct.pipeline.reconstruct`)
and writes its GLB and JSON as result files; a ``"reconstruction"`` job completes them with
the crowns of an optical scan (:func:`toothseg.ct.complete.complete_teeth`) and writes GLB,
JSON and a zip of STL files (those two: :mod:`toothseg_worker.volume_jobs`).

The runner owns every transition out of ``running``: it claims a job, reports stage and
progress to the store, honours a cancel request at the next stage boundary, writes the
result files and records ``succeeded`` / ``failed`` / ``canceled``.  All writes are
compare-and-set on (state, owner), so a job that was canceled, deleted or handed to
another worker meanwhile is left alone.
"""

from __future__ import annotations

import logging
import os
import time
import traceback
from collections.abc import Callable
from typing import Any

from toothseg_jobs.problems import problem, problem_of_error
from toothseg_jobs.settings import ServiceSettings
from toothseg_jobs.storage import Storage
from toothseg_jobs.store.base import Job, JobStore
from toothseg_worker.volume_jobs import run_ct, run_reconstruction

log = logging.getLogger("toothseg.worker")


class JobCanceled(Exception):
    """The job was canceled while running."""


class JobLost(Exception):
    """The job is no longer ours (deleted, or reassigned after we were presumed dead)."""


def _stage_order(kind: str = "segment") -> list[str]:
    """The progress stages of a job of ``kind``, in order (a CT job: the reconstruction's)."""
    try:
        if kind == "ct":
            from toothseg.ct.pipeline import STAGES as CT_STAGES

            return [s for s, _ in CT_STAGES]
        if kind == "reconstruction":
            from toothseg.ct.complete import STAGES as COMPLETE_STAGES

            return [s for s, _ in COMPLETE_STAGES]
        from toothseg.auto.pipeline import STAGES

        return [s for s, _ in STAGES]
    except (ImportError, AttributeError):
        return []


def lower_priority(settings: ServiceSettings) -> int:
    """Raise this worker process's nice value by ``settings.worker_nice``; returns the new value.

    Segmentation is CPU-bound; the API shares the cores in the embedded mode (and often in
    a small scale-out deployment), and a status poll must not wait behind a job.
    """
    return os.nice(settings.worker_nice)  # os.nice(0) just reads it


def load_model_or_error(settings: ServiceSettings) -> tuple[Any, str | None]:
    """Load the model once per worker process; (model, None) or (None, reason)."""
    try:
        from toothseg.auto.pipeline import load_model, warm_up

        model = load_model(settings.model_path, settings)
        warm_up()  # heavy imports now, not in the first job
        return model, None
    except Exception as exc:  # a broken model must not kill the worker: jobs fail with a reason
        log.error("model could not be loaded: %s", exc)
        return None, f"{type(exc).__name__}: {exc}"


def run_job(
    job: Job,
    owner: str,
    store: JobStore,
    storage: Storage,
    settings: ServiceSettings,
    model: Any,
    model_error: str | None = None,
    on_finished: Callable[[Job], None] | None = None,
) -> Job | None:
    """Execute a job already claimed by ``owner`` (state ``running``).

    Returns the final job document, or None when the job stopped being ours.
    """
    jid = job["id"]
    kind = job.get("kind", "segment")
    order = _stage_order(kind)
    last_write = [0.0]

    def report(stage: str, fraction: float) -> None:
        """Record that ``stage`` is now running at ``fraction``; stop if canceled or lost."""
        now = time.time()
        cur = store.update(
            jid,
            {"stage": stage, "progress": round(float(fraction), 4), "updated_at": now},
            expect_states=("running",),
            expect_owner=owner,
        )
        last_write[0] = now
        if cur is None:
            raise JobLost(jid)
        if cur.get("cancel_requested"):
            raise JobCanceled(jid)

    def progress(stage: str, fraction: float) -> None:
        """The pipeline's callback: ``stage`` just finished, so the next one runs."""
        nxt = stage
        if stage in order and order.index(stage) + 1 < len(order):
            nxt = order[order.index(stage) + 1]
        report(nxt, fraction)

    final: dict[str, Any]
    started = time.time()
    try:
        if kind == "mesh":
            final = _run_mesh(job, storage, settings, model, model_error, progress, report)
        elif kind == "ct":
            report(order[0] if order else "load", 0.0)
            final = run_ct(job, storage, settings, progress)
        elif kind == "reconstruction":
            report(order[0] if order else "load_optical", 0.0)

            def recon_progress(stage: str, fraction: float) -> None:
                # the CT pipeline's own stages report within the reconstruction's "ct"
                if stage.startswith("ct/"):
                    report("ct", fraction)
                else:
                    progress(stage, fraction)

            final = run_reconstruction(job, storage, settings, recon_progress)
        else:
            final = _run_segment(job, storage, settings, model, model_error, progress)
    except JobLost:
        log.warning("job %s is no longer owned by %s; dropping it", jid, owner)
        return None
    except JobCanceled:
        final = {"state": "canceled"}
    except Exception as exc:
        final = {"state": "failed", "error": _problem_of(exc, job)}
        if final["error"]["status"] >= 500:
            log.error("job %s failed:\n%s", jid, traceback.format_exc())
    now = time.time()
    final.update(
        finished_at=now,
        updated_at=now,
        stage=None,
        expires_at=now + float(job.get("ttl_s") or settings.result_ttl_s),
        wall_ms=round((now - started) * 1e3, 3),
    )
    if final["state"] == "succeeded":
        final["progress"] = 1.0
    done = store.update(jid, final, expect_states=("running",), expect_owner=owner)
    if done is None:
        # canceled-and-deleted or reassigned meanwhile: don't leave orphan files
        if store.get(jid) is None:
            storage.delete_job_files(jid)
        return None
    storage.delete_scan(jid)
    if done["state"] == "succeeded" and done.get("timings_ms"):
        try:
            timings = done["timings_ms"]
            if kind in _TIMING_PREFIX:  # their stages are not the segmentation's
                timings = {f"{_TIMING_PREFIX[kind]}{k}": v for k, v in timings.items()}
            store.record_stage_timings(timings)
        except Exception:
            log.exception("could not record stage timings")
    if on_finished is not None:
        on_finished(done)
    return done


def _run_segment(
    job: Job,
    storage: Storage,
    settings: ServiceSettings,
    model: Any,
    model_error: str | None,
    progress: Callable[[str, float], None],
) -> dict[str, Any]:
    """The automatic segmentation of a ``kind: segment`` job: result files + summary."""
    jid = job["id"]
    if model is None:
        from toothseg.errors import ModelError

        raise ModelError(f"the worker has no usable model: {model_error}")
    from toothseg.auto.pipeline import segment
    from toothseg.export import patient_id, to_glb_bytes, to_json_bytes

    scan = storage.root / job["scan_file"]
    seg = segment(
        str(scan),
        jaw=job.get("jaw", "auto"),
        model=model,
        settings=settings,
        progress=progress,
        file_type=job.get("input", {}).get("format"),
        missing_teeth=job.get("missing_teeth") or None,
        dentition=job.get("dentition"),
    )
    t0 = time.perf_counter()
    files = {}
    for fmt in job.get("formats", ["json", "glb"]):
        # id_patient from the upload's file name, as `toothseg segment FILE` writes it
        pid = patient_id((job.get("input") or {}).get("filename"))
        data = to_json_bytes(seg, pid) if fmt == "json" else to_glb_bytes(seg)
        sha = storage.write_atomic(storage.result_path(jid, fmt), data)
        files[fmt] = {"bytes": len(data), "sha256": sha}
    timings = dict(seg.timings_ms)
    timings["export"] = round((time.perf_counter() - t0) * 1e3, 3)
    try:
        teeth = seg.teeth()
    except Exception:  # the summary is a convenience; never fail a job for it
        teeth = []
    labels = sorted({int(v) for v in seg.labels.tolist() if v})
    return {
        "state": "succeeded",
        # the exact counts of the parsed scan (the upload only counted them from the header)
        "input": {
            **(job.get("input") or {}),
            "n_vertices": int(len(seg.labels)),
            "n_faces": int(len(seg.face_labels)),
        },
        "result": {
            "jaw": seg.jaw,
            "n_teeth": len(labels),
            "fdi": labels,
            "teeth": teeth,
            "model": dict(seg.model),
            "version": seg.version,
            "files": files,
            "numbering_confidence": (
                round(float(seg.numbering_confidence), 4)
                if seg.numbering_confidence == seg.numbering_confidence
                else None
            ),
            "warnings": list(seg.warnings),
        },
        "repairs": list(seg.repairs),
        "timings_ms": timings,
    }


#: the prefix of the stage timings each kind with its own stages records
_TIMING_PREFIX = {"ct": "ct_", "reconstruction": "reconstruction_"}

#: share of the progress bar a mesh job gives the automatic segmentation
_MESH_SEGMENT_SHARE = 0.8


def _run_mesh(
    job: Job,
    storage: Storage,
    settings: ServiceSettings,
    model: Any,
    model_error: str | None,
    progress: Callable[[str, float], None],
    report: Callable[[str, float], None],
) -> dict[str, Any]:
    """The pre-computation of a ``kind: mesh`` job (interactive partition).

    Runs the automatic segmentation when the worker has a model (for the FDI
    suggestion and the labels kept by ``PUT /v1/meshes/{id}/labels``; a scan it
    cannot segment still gets a context, without automatic labels), then
    :func:`~toothseg.interactive.context.prepare_partition`, and writes the context
    to ``storage.partition_path(id)``, where every API process finds it.
    """
    import numpy as np

    from toothseg import __version__
    from toothseg.errors import ToothSegError
    from toothseg.interactive.context import prepare_partition
    from toothseg.io.mesh_io import load_mesh

    jid = job["id"]
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    mesh = load_mesh(
        str(storage.root / job["scan_file"]),
        file_type=job.get("input", {}).get("format"),
        max_faces=settings.max_faces,
    )
    timings["load"] = round((time.perf_counter() - t0) * 1e3, 3)
    requested_jaw = job.get("jaw", "auto")
    auto_labels = None
    jaw = None if requested_jaw == "auto" else requested_jaw
    auto_error: str | None = None
    model_info: dict[str, str] | None = None
    if model is None:
        auto_error = f"no automatic labels: the worker has no usable model ({model_error})"
    else:
        from toothseg.auto.pipeline import segment

        def seg_progress(stage: str, fraction: float) -> None:
            progress(stage, _MESH_SEGMENT_SHARE * fraction)

        try:
            seg = segment(
                mesh, jaw=requested_jaw, model=model, settings=settings, progress=seg_progress
            )
        except ToothSegError as exc:
            auto_error = f"no automatic labels: {type(exc).__name__}: {exc}"
            log.warning("mesh job %s: automatic segmentation failed: %s", jid, exc)
        else:
            auto_labels, jaw = seg.labels, seg.jaw
            model_info = dict(seg.model)
            timings.update({f"segment_{k}": v for k, v in seg.timings_ms.items()})
    report("prepare_partition", _MESH_SEGMENT_SHARE if model is not None else 0.1)
    t0 = time.perf_counter()
    ctx = prepare_partition(mesh, auto_labels=auto_labels, jaw=jaw, max_faces=settings.max_faces)
    data = ctx.to_bytes()
    timings["prepare_partition"] = round((time.perf_counter() - t0) * 1e3, 3)
    report("write", 0.95)
    t0 = time.perf_counter()
    sha = storage.write_atomic(storage.partition_path(jid), data)
    timings["write"] = round((time.perf_counter() - t0) * 1e3, 3)
    teeth: list[int] = []
    if auto_labels is not None:
        teeth = [int(c) for c in np.unique(auto_labels) if c > 0]
    return {
        "state": "succeeded",
        "input": {
            **(job.get("input") or {}),
            "n_vertices": int(mesh.n_vertices),
            "n_faces": int(mesh.n_faces),
        },
        "result": {
            "n_vertices": int(ctx.n_input_vertices),
            "n_faces": int(mesh.n_faces),
            "jaw": ctx.jaw,
            "auto_teeth": teeth,
            "auto_error": auto_error,
            "model": model_info,
            "version": __version__,
            "context": {"bytes": len(data), "sha256": sha},
        },
        "repairs": list(ctx.repairs),
        "timings_ms": timings,
    }


def _user_facing(message: str, job: Job) -> str:
    """``message`` with the stored scan's (and optical scan's) path and name replaced by the
    user's file name."""
    for file_key, summary_key in (("scan_file", "input"), ("optical_file", "optical")):
        stored = str(job.get(file_key) or "")
        filename = str((job.get(summary_key) or {}).get("filename") or "")
        if not stored or not filename:
            continue
        for internal in sorted({stored, stored.rsplit("/", 1)[-1]}, key=len, reverse=True):
            message = message.replace(internal, filename)
    return message


def _problem_of(exc: Exception, job: Job | None = None) -> dict[str, Any]:
    from toothseg.errors import ToothSegError

    if isinstance(exc, ToothSegError):
        return problem_of_error(exc, _user_facing(str(exc), job) if job is not None else str(exc))
    name = type(exc).__name__
    if name in ("SoftTimeLimitExceeded", "TimeLimitExceeded"):
        return problem(
            500,
            "the job ran past the worker's time limit",
            code="time-limit",
            title="Time limit exceeded",
        )
    if isinstance(exc, MemoryError):
        return problem(
            500,
            "the worker ran out of memory on this scan",
            code="out-of-memory",
            title="Out of memory",
        )
    return problem(
        500, "internal error while segmenting; the incident was logged", code="internal-error"
    )
