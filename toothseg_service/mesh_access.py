"""The interactive partition behind ``/v1/meshes``: finding a ready mesh job, its context,
one tooth's partition and the saved labelling (what the routes in
:mod:`toothseg_service.routes.meshes` run in the thread pool)."""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Any

from fastapi import Request
from fastapi.responses import FileResponse

from toothseg_jobs.problems import ProblemError, problem_of_error
from toothseg_service.auth import Principal
from toothseg_service.context import ServiceContext
from toothseg_service.context_cache import CachedContext, context_cache
from toothseg_service.job_access import ID_RE, base_url
from toothseg_service.schemas import LabelsRequest, PartitionRequest

if TYPE_CHECKING:
    from toothseg.errors import ToothSegError


def mesh_job(
    ctx: ServiceContext, mesh_id: str, status: int, principal: Principal
) -> dict[str, Any]:
    """The mesh job ``mesh_id``; ``status`` (404 or 422) if none or another tenant's."""
    job = ctx.store.get(mesh_id) if ID_RE.match(mesh_id) else None
    if job is None or not principal.owns(job):
        raise ProblemError(
            status,
            f"no mesh {mesh_id}: upload the scan with POST /v1/meshes first (meshes "
            "expire with their job)",
            code="mesh-not-found",
            mesh_id=mesh_id,
        )
    if job.get("kind", "segment") != "mesh":
        raise ProblemError(
            status,
            f"{mesh_id} is a segmentation job, not a mesh: upload the scan with POST /v1/meshes",
            code="mesh-not-found",
            mesh_id=mesh_id,
        )
    return job


def ready_mesh(ctx: ServiceContext, mesh_id: str, principal: Principal) -> dict[str, Any]:
    """A mesh whose pre-computation succeeded: 422 unknown, 409 not ready / failed / canceled."""
    job = mesh_job(ctx, mesh_id, 422, principal)
    state = job["state"]
    if state in ("queued", "running"):
        raise ProblemError(
            409,
            f"the mesh is {state}: its pre-computation is not ready; retry after the "
            "Retry-After delay",
            code="mesh-not-ready",
            headers={"Retry-After": str(ctx.settings.retry_after_s)},
            state=state,
            progress=float(job.get("progress") or 0.0),
        )
    if state == "failed":
        err = job.get("error") or {}
        raise ProblemError(
            409,
            f"the mesh's pre-computation failed: {err.get('detail', 'no reason recorded')}",
            code="mesh-failed",
            state=state,
            job_error=err or None,
        )
    if state != "succeeded":
        raise ProblemError(
            409, f"the mesh is {state}; upload it again", code="mesh-failed", state=state
        )
    return job


def mesh_context(request: Request, ctx: ServiceContext, mesh_id: str) -> tuple[CachedContext, bool]:
    """The mesh's partition context from this process's cache, and whether it was a hit (422
    problem when the file is gone or unreadable)."""
    from toothseg.errors import ToothSegError

    path = ctx.storage.partition_path(mesh_id)
    try:
        return context_cache(request).get(path)
    except FileNotFoundError:
        raise ProblemError(
            422,
            f"the pre-computation of mesh {mesh_id} is gone (deleted or expired); "
            "upload the scan again",
            code="mesh-not-found",
            mesh_id=mesh_id,
        ) from None
    except ToothSegError as exc:
        raise ProblemError(
            422,
            f"the pre-computation of mesh {mesh_id} cannot be read by this server "
            f"({exc}); upload the scan again",
            code="context-unreadable",
        ) from None


def library_problem(exc: ToothSegError) -> ProblemError:
    """The problem a library error maps to (its own status, title and code)."""
    doc = problem_of_error(exc)
    return ProblemError(doc["status"], doc["detail"], code=exc.code, title=doc["title"])


def run_partition(entry: CachedContext, body: PartitionRequest) -> dict[str, Any]:
    """One tooth cut off with the request's two clicks, under the context's lock."""
    from toothseg.errors import ToothSegError
    from toothseg.interactive.partition import partition_tooth

    points = [list(p) for p in body.points]
    with entry.lock:
        try:
            part = partition_tooth(
                entry.ctx,
                points,
                refine_lingual=body.refine_lingual,
                inside=None if body.inside is None else list(body.inside),
                outside=None if body.outside is None else list(body.outside),
            )
        except ToothSegError as exc:
            raise library_problem(exc) from None
    return part.to_dict()


def save_labels(
    ctx: ServiceContext, mesh_id: str, entry: CachedContext, body: LabelsRequest
) -> dict[str, Any]:
    """Merge the request's teeth over the automatic labels, write the labelling to the mesh's
    ``labels.json`` and return its summary (422 problem for a tooth of the other jaw)."""
    import numpy as np

    from toothseg import __version__
    from toothseg.errors import ToothSegError
    from toothseg.interactive.partition import merge_labels
    from toothseg_service.schemas import LOWER_FDI, UPPER_FDI

    pctx = entry.ctx
    n = int(pctx.n_input_vertices)
    wrong = sorted(
        t.fdi
        for t in body.teeth
        if (pctx.jaw == "lower" and t.fdi in UPPER_FDI)
        or (pctx.jaw == "upper" and t.fdi in LOWER_FDI)
    )
    if wrong:
        raise ProblemError(
            422,
            f"tooth {', '.join(map(str, wrong))} is not in the {pctx.jaw} jaw, and mesh "
            f"{mesh_id} is a "
            f"{pctx.jaw} jaw ({'31-38, 41-48' if pctx.jaw == 'lower' else '11-18, 21-28'})",
            code="validation-error",
            jaw=pctx.jaw,
        )
    base = None
    if body.keep_automatic:
        base = pctx.input_auto_labels()  # per input vertex, as the model labelled them
    teeth = [(t.fdi, t.vertices) for t in body.teeth]
    try:
        labels = merge_labels(n, teeth, base=base)
    except ToothSegError as exc:
        raise library_problem(exc) from None
    codes = np.unique(labels[labels > 0])
    instances = np.where(labels > 0, np.searchsorted(codes, labels) + 1, 0).astype(np.int32)
    given = sorted(int(t.fdi) for t in body.teeth)
    jaws = {"upper" if c < 30 else "lower" for c in codes.tolist()}
    jaw = jaws.pop() if len(jaws) == 1 else pctx.jaw
    counts = np.bincount(labels, minlength=int(codes.max()) + 1 if codes.size else 1)
    doc = {
        "id_patient": "",
        "jaw": jaw,
        "labels": labels.astype(int).tolist(),
        "instances": instances.astype(int).tolist(),
        "teeth": [
            {
                "fdi": int(c),
                "vertex_count": int(counts[c]),
                "source": "interactive" if int(c) in given else "automatic",
            }
            for c in codes
        ],
        "n_vertices": n,
        "keep_automatic": bool(body.keep_automatic),
        "version": __version__,
        "mesh_id": mesh_id,
    }
    data = json.dumps(doc, separators=(",", ":")).encode()
    sha = ctx.storage.write_atomic(ctx.storage.labels_path(mesh_id), data)
    return {
        "n_teeth": int(codes.size),
        "fdi": [int(c) for c in codes],
        "interactive": given,
        "n_vertices": n,
        "sha256": sha,
        "links": {"self": f"{base_url(ctx)}/v1/meshes/{mesh_id}/labels"},
    }


def saved_labels_response(ctx: ServiceContext, mesh_id: str, principal: Principal) -> FileResponse:
    """The labelling saved for a ready mesh (404 problem when none was saved yet)."""
    ready_mesh(ctx, mesh_id, principal)
    path = ctx.storage.labels_path(mesh_id)
    if not path.exists():
        raise ProblemError(
            404,
            f"no labels saved for mesh {mesh_id} yet: PUT /v1/meshes/{mesh_id}/labels first",
            code="labels-not-found",
        )
    return FileResponse(
        path,
        media_type="application/json",
        filename=f"{mesh_id}.labels.json",
        headers={"Cache-Control": "private, no-cache"},
    )
