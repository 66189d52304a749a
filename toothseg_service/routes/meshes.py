"""/v1/meshes: interactive two-click tooth partition (paper 001).

``POST /v1/meshes`` queues a job of ``kind: mesh`` through the same upload path, store and
workers as ``POST /v1/jobs``.  The worker runs the automatic segmentation (for the FDI
suggestion), :func:`~toothseg.interactive.context.prepare_partition`, and writes the context to
``<data_dir>/jobs/<id>/partition.npz`` on the shared storage.  Clicks are then answered
synchronously by whichever API process receives them: it reads that file (the job record
in the shared store says whether it is ready), keeps the last
:data:`~toothseg_service.context_cache.CONTEXT_CACHE_SIZE`
contexts in memory with their caches warm, and runs
:func:`~toothseg.interactive.partition.partition_tooth` in the thread pool.
"""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, JSONResponse

from toothseg_jobs.problems import ProblemError
from toothseg_service.admission import accept_upload
from toothseg_service.auth import Principal
from toothseg_service.context import ServiceContext, get_ctx
from toothseg_service.job_access import polled_job_response, wait_for_job
from toothseg_service.mesh_access import (
    mesh_context,
    mesh_job,
    ready_mesh,
    run_partition,
    save_labels,
    saved_labels_response,
)
from toothseg_service.routes.common import (
    MESH_BODY,
    accepted_headers,
    idempotency_parameter,
    prefer_parameter,
    problem_responses,
    require_key,
    waited_headers,
)
from toothseg_service.schemas import (
    _MESH_EXAMPLE,
    Job,
    LabelsRequest,
    LabelsSummary,
    PartitionDoc,
    PartitionRequest,
)

router = APIRouter(prefix="/v1", tags=["meshes"])

_MESH_CONTENT = {"application/json": {"example": _MESH_EXAMPLE}}


@router.post(
    "/meshes",
    status_code=202,
    response_model=Job,
    operation_id="submitMesh",
    summary="Upload a scan for interactive partition",
    openapi_extra={
        "requestBody": MESH_BODY,
        "parameters": [
            idempotency_parameter("mesh", "mesh-2026-05-09-0001"),
            prefer_parameter("mesh"),
        ],
    },
    responses={
        201: {
            "model": Job,
            "description": "With `Prefer: wait=N`: the mesh reached a terminal state within N "
            "seconds.",
            "content": _MESH_CONTENT,
            "headers": {"Location": accepted_headers("mesh")["Location"], **waited_headers()},
        },
        202: {
            "description": "Accepted; poll the Location until `succeeded` (or wait with "
            "`Prefer: wait=N`), then send clicks.",
            "content": _MESH_CONTENT,
            "headers": {**accepted_headers("mesh"), **waited_headers()},
        },
        **problem_responses(400, 401, 413, 415, 422, 503),
    },
)
async def submit_mesh(
    request: Request,
    ctx: ServiceContext = Depends(get_ctx),
    principal: Principal = Depends(require_key),
) -> JSONResponse:
    """Upload a scan (multipart, optional `jaw` and `callback_url`); a worker pre-computes its
    partition context (and its automatic labels, for the FDI suggestions)."""
    return await accept_upload(request, ctx, principal, "mesh")


@router.get(
    "/meshes/{mesh_id}",
    response_model=Job,
    operation_id="getMesh",
    summary="Mesh state, progress and pre-computation summary",
    openapi_extra={"parameters": [prefer_parameter("mesh")]},
    responses={
        200: {
            "content": _MESH_CONTENT,
            "description": "The mesh job (with `Prefer: wait=N`: once terminal, or after N "
            "seconds).",
            "headers": waited_headers(),
        },
        **problem_responses(401, 404, 422),
    },
)
async def get_mesh(
    mesh_id: str,
    request: Request,
    ctx: ServiceContext = Depends(get_ctx),
    principal: Principal = Depends(require_key),
) -> JSONResponse:
    job = await run_in_threadpool(mesh_job, ctx, mesh_id, 404, principal)
    waited, extra = await wait_for_job(request, ctx, job)
    if waited is None:
        raise ProblemError(404, f"no mesh {mesh_id}", code="mesh-not-found", mesh_id=mesh_id)
    return polled_job_response(ctx, waited, extra)


@router.post(
    "/meshes/{mesh_id}/partitions",
    response_model=PartitionDoc,
    operation_id="createPartition",
    summary="Cut one tooth off with two clicks",
    responses={
        200: {
            "description": "The tooth: boundary polyline, vertex ids, suggested FDI number. "
            "`X-Context-Cache: hit|miss` tells whether this process had the mesh in memory.",
            "headers": {"X-Context-Cache": {"schema": {"type": "string", "enum": ["hit", "miss"]}}},
        },
        **problem_responses(401, 409, 422),
    },
)
async def create_partition(
    mesh_id: str,
    body: PartitionRequest,
    request: Request,
    ctx: ServiceContext = Depends(get_ctx),
    principal: Principal = Depends(require_key),
) -> JSONResponse:
    """Two clicks at the interproximal gaps either side of one tooth.  422 for an unknown mesh,
    clicks off the mesh, further apart than a tooth or on the same side (`invalid-clicks`), or no
    closed boundary (`partition-failed`); 409 while the mesh is not ready or if it failed."""
    await run_in_threadpool(ready_mesh, ctx, mesh_id, principal)
    entry, hit = await run_in_threadpool(mesh_context, request, ctx, mesh_id)
    doc = await run_in_threadpool(run_partition, entry, body)
    return JSONResponse(doc, headers={"X-Context-Cache": "hit" if hit else "miss"})


@router.put(
    "/meshes/{mesh_id}/labels",
    response_model=LabelsSummary,
    operation_id="saveLabels",
    summary="Save a labelling: interactive teeth merged over the automatic labels",
    responses=problem_responses(401, 409, 422),
)
async def put_labels(
    mesh_id: str,
    body: LabelsRequest,
    request: Request,
    ctx: ServiceContext = Depends(get_ctx),
    principal: Principal = Depends(require_key),
) -> JSONResponse:
    """Each given tooth replaces the automatic tooth of its FDI number and whatever else lies
    under it (`keep_automatic`, the default) or is laid over all gum.  422 for overlapping
    teeth, a bad FDI number or vertex id, an unknown mesh."""
    await run_in_threadpool(ready_mesh, ctx, mesh_id, principal)
    entry, _hit = await run_in_threadpool(mesh_context, request, ctx, mesh_id)
    summary = await run_in_threadpool(save_labels, ctx, mesh_id, entry, body)
    return JSONResponse(summary)


@router.get(
    "/meshes/{mesh_id}/labels",
    operation_id="getLabels",
    summary="The saved labelling (Teeth3DS-style JSON)",
    response_class=FileResponse,
    responses={
        200: {
            "description": "`{id_patient, jaw, labels, instances, teeth, ...}`, one label per "
            "vertex of the upload.",
            "content": {
                "application/json": {
                    "schema": {"$ref": "#/components/schemas/SavedLabels"},
                    "example": {
                        "id_patient": "",
                        "jaw": "lower",
                        "labels": [0, 0, 44, 44],
                        "instances": [0, 0, 1, 1],
                    },
                }
            },
        },
        **problem_responses(401, 404, 409, 422),
    },
)
def get_labels(
    mesh_id: str,
    ctx: ServiceContext = Depends(get_ctx),
    principal: Principal = Depends(require_key),
) -> FileResponse:
    return saved_labels_response(ctx, mesh_id, principal)
