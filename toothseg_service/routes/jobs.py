"""/v1/jobs: submit, poll, list, fetch results, cancel / delete.

The routes declare the API (paths, parameters, OpenAPI); what they do is in
:mod:`toothseg_service.admission` (the upload) and :mod:`toothseg_service.job_access`.
"""

from __future__ import annotations

from typing import Any, Literal

from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse

from toothseg_jobs.problems import ProblemError
from toothseg_service.admission import accept_upload
from toothseg_service.auth import Principal
from toothseg_service.context import ServiceContext, get_ctx
from toothseg_service.job_access import (
    cancel_or_delete,
    job_page,
    owned_job,
    polled_job_response,
    result_response,
    wait_for_job,
)
from toothseg_service.routes.common import (
    SUBMIT_BODY,
    accepted_headers,
    idempotency_parameter,
    prefer_parameter,
    problem_responses,
    require_key,
    waited_headers,
)
from toothseg_service.schemas import Job, JobList

router = APIRouter(prefix="/v1", tags=["jobs"])


@router.post(
    "/jobs",
    status_code=202,
    response_model=Job,
    operation_id="submitJob",
    summary="Submit a scan for segmentation",
    openapi_extra={
        "requestBody": SUBMIT_BODY,
        "parameters": [
            idempotency_parameter("job", "scan-2026-05-09-0001"),
            prefer_parameter("job"),
        ],
    },
    responses={
        201: {
            "model": Job,
            "description": "With `Prefer: wait=N`: the job reached a terminal state within N "
            "seconds (succeeded, failed with `error`, or canceled).",
            "headers": {"Location": accepted_headers("job")["Location"], **waited_headers()},
        },
        202: {
            "description": "Accepted; poll the Location (or wait on it with `Prefer: wait=N`).",
            "headers": {**accepted_headers("job"), **waited_headers()},
        },
        **problem_responses(400, 401, 413, 415, 422, 503),
    },
)
async def submit_job(
    request: Request,
    ctx: ServiceContext = Depends(get_ctx),
    principal: Principal = Depends(require_key),
) -> JSONResponse:
    """Upload a scan (multipart) with optional `jaw`, `formats`, `callback_url` and the numbering
    hints `missing_teeth` and `dentition`."""
    return await accept_upload(request, ctx, principal, "segment")


@router.get(
    "/jobs",
    response_model=JobList,
    operation_id="listJobs",
    summary="List jobs, newest first (cursor pagination)",
    responses=problem_responses(401, 422),
)
def list_jobs(
    limit: int = Query(
        20, ge=1, le=1000, description="Page size (capped by the server's list_page_max)."
    ),
    cursor: str | None = Query(
        None, pattern=r"^[0-9a-f]{24}$", description="next_cursor of the previous page."
    ),
    state: Literal["queued", "running", "succeeded", "failed", "canceled"] | None = Query(None),
    ctx: ServiceContext = Depends(get_ctx),
    principal: Principal = Depends(require_key),
) -> dict[str, Any]:
    """Only the caller's own jobs (an admin key sees every tenant's)."""
    return job_page(ctx, principal, limit, cursor, state)


@router.get(
    "/jobs/{job_id}",
    response_model=Job,
    operation_id="getJob",
    summary="Job state, progress, timings, repairs, error",
    openapi_extra={"parameters": [prefer_parameter("job")]},
    responses={
        200: {
            "description": "The job (with `Prefer: wait=N`: once terminal, or its state after N "
            "seconds).",
            "headers": {
                **waited_headers(),
                "Retry-After": {
                    "schema": {"type": "integer"},
                    "description": "While queued or running.",
                },
            },
        },
        **problem_responses(401, 404, 422),
    },
)
async def get_job(
    job_id: str,
    request: Request,
    ctx: ServiceContext = Depends(get_ctx),
    principal: Principal = Depends(require_key),
) -> JSONResponse:
    """`Prefer: wait=N` answers as soon as the job is terminal, or after N seconds; the wait
    holds no thread and no worker."""
    job = await run_in_threadpool(owned_job, ctx, job_id, principal)
    waited, extra = await wait_for_job(request, ctx, job)
    if waited is None:
        raise ProblemError(404, f"no job {job_id}", code="job-not-found")
    return polled_job_response(ctx, waited, extra)


@router.get(
    "/jobs/{job_id}/result",
    operation_id="getJobResult",
    summary="The segmentation as Teeth3DS JSON or GLB (any job kind's result files)",
    response_class=Response,
    responses={
        200: {
            "description": "The result. `ETag` is the sha256 of the file; gzip on "
            "`Accept-Encoding: gzip`.",
            "content": {
                "application/json": {
                    "schema": {"$ref": "#/components/schemas/ResultDocument"},
                    "example": {
                        "id_patient": "lower_jaw",
                        "jaw": "lower",
                        "labels": [0, 0, 31, 31],
                        "instances": [0, 0, 1, 1],
                    },
                },
                "model/gltf-binary": {
                    "schema": {"type": "string", "format": "binary"},
                    "example": "(binary glTF 2.0: magic 'glTF', version 2)",
                },
                "application/zip": {
                    "schema": {"type": "string", "format": "binary"},
                    "example": "(a reconstruction's zip of STL files tooth_NN.stl)",
                },
            },
            "headers": {"ETag": {"schema": {"type": "string"}}},
        },
        304: {"description": "Not modified (If-None-Match matched the ETag)."},
        **problem_responses(401, 404, 409, 422),
    },
)
def get_result(
    job_id: str,
    request: Request,
    format: Literal["json", "glb", "stl-zip"] = Query(
        "json",
        description="json (Teeth3DS labels) or glb (coloured mesh); a CT job's or a "
        "reconstruction's own json and glb, a reconstruction's stl-zip.",
    ),
    ctx: ServiceContext = Depends(get_ctx),
    principal: Principal = Depends(require_key),
) -> Response:
    return result_response(ctx, request, job_id, format, principal)


@router.delete(
    "/jobs/{job_id}",
    operation_id="cancelJob",
    summary="Cancel a queued or running job; delete a finished one with its files",
    status_code=204,
    responses={
        200: {"model": Job, "description": "A queued job was canceled."},
        202: {"model": Job, "description": "A running job will stop at its next stage boundary."},
        204: {"description": "The finished job and its files were deleted."},
        **problem_responses(401, 404),
    },
)
def delete_job(
    job_id: str, ctx: ServiceContext = Depends(get_ctx), principal: Principal = Depends(require_key)
) -> Response:
    """Idempotent: a retried DELETE of a queued job finds it canceled and answers 200 again; a
    canceled job stays readable until it expires.  Succeeded and failed jobs are deleted (204)."""
    return cancel_or_delete(ctx, job_id, principal)
