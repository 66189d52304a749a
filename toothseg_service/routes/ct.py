"""/v1/ct: a CT / CBCT volume in, one closed mesh per tooth out (issue 13, ``toothseg ct``).

``POST /v1/ct`` queues a job of ``kind: ct`` through the same upload path, store, queue and
workers as ``POST /v1/jobs`` (:func:`~toothseg_service.admission.accept_upload`; the volume's
own checks are :mod:`toothseg_service.volume_upload`).  The worker runs
:func:`toothseg.ct.pipeline.reconstruct` and writes ``result.glb`` and ``result.json``,
served here (and at ``/v1/jobs/{id}/result``) by the same result mechanism.
"""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.responses import JSONResponse

from toothseg_service.admission import accept_upload
from toothseg_service.auth import Principal
from toothseg_service.context import ServiceContext, get_ctx
from toothseg_service.ct_schemas import _CT_EXAMPLE, CT_JAWS
from toothseg_service.job_access import cancel_or_delete, result_response
from toothseg_service.routes.common import (
    SUBMIT_BODY,
    delete_responses,
    get_responses,
    idempotency_parameter,
    polled_kind_job,
    prefer_parameter,
    problem_responses,
    require_key,
    submit_responses,
)
from toothseg_service.schemas import Job

router = APIRouter(prefix="/v1", tags=["ct"])

_CT_CONTENT = {"application/json": {"example": _CT_EXAMPLE}}
_PROPS = SUBMIT_BODY["content"]["multipart/form-data"]["schema"]["properties"]  # type: ignore[index]

#: the multipart body of ``POST /v1/ct``
CT_BODY = {
    "required": True,
    "content": {
        "multipart/form-data": {
            "schema": {
                "type": "object",
                "required": ["file"],
                "properties": {
                    "file": {
                        "type": "string",
                        "format": "binary",
                        "description": "The volume: NIfTI (.nii, .nii.gz), NRRD (.nrrd, "
                        "data attached) "
                        "or a zip of one DICOM series (.zip).",
                    },
                    "jaw": {
                        "type": "string",
                        "enum": list(CT_JAWS),
                        "default": "both",
                        "description": "Which teeth to return.",
                    },
                    "threshold_hu": {
                        "type": "number",
                        "minimum": -1000,
                        "maximum": 4000,
                        "description": "Tooth threshold in HU (default: from the volume's "
                        "histogram).",
                        "example": 1400,
                    },
                    "formats": _PROPS["formats"],
                    "callback_url": _PROPS["callback_url"],
                },
            },
            "encoding": {"file": {"contentType": "application/octet-stream"}},
        }
    },
}


@router.post(
    "/ct",
    status_code=202,
    response_model=Job,
    operation_id="submitCtJob",
    summary="Upload a CT / CBCT volume: every tooth, crown and root, as its own closed mesh",
    openapi_extra={
        "requestBody": CT_BODY,
        "parameters": [
            idempotency_parameter("CT job", "cbct-2026-05-09-0001"),
            prefer_parameter("CT job"),
        ],
    },
    responses={
        **submit_responses("CT job", _CT_CONTENT, "download the GLB and the JSON."),
        **problem_responses(400, 401, 413, 415, 422, 503),
    },
)
async def submit_ct(
    request: Request,
    ctx: ServiceContext = Depends(get_ctx),
    principal: Principal = Depends(require_key),
) -> JSONResponse:
    """Upload a volume (multipart) with optional `jaw`, `threshold_hu`, `formats` and
    `callback_url`.  The header is checked at once (format, voxel count against
    `max_volume_voxels`, a zip's member paths and sizes); the worker reads the volume."""
    return await accept_upload(request, ctx, principal, "ct")


@router.get(
    "/ct/{job_id}",
    response_model=Job,
    operation_id="getCtJob",
    summary="CT job state, progress per stage, timings, error",
    openapi_extra={"parameters": [prefer_parameter("CT job")]},
    responses=get_responses("CT job", _CT_CONTENT),
)
async def get_ct(
    job_id: str,
    request: Request,
    ctx: ServiceContext = Depends(get_ctx),
    principal: Principal = Depends(require_key),
) -> JSONResponse:
    return await polled_kind_job(request, ctx, job_id, principal, "ct")


@router.get(
    "/ct/{job_id}/result",
    operation_id="getCtJobResult",
    summary="The teeth as GLB (one node tooth_NN per tooth) or their measurements as JSON",
    response_class=Response,
    responses={
        200: {
            "description": "The result. `ETag` is the sha256 of the file; gzip on "
            "`Accept-Encoding: gzip`.",
            "content": {
                "application/json": {
                    "schema": {"$ref": "#/components/schemas/CTResultDocument"},
                    "example": {
                        "frame": "RAS",
                        "threshold_hu": 1612.5,
                        "spacing": [0.3, 0.3, 0.3],
                        "teeth": [],
                        "timings_ms": {"total": 9800.1},
                    },
                },
                "model/gltf-binary": {
                    "schema": {"type": "string", "format": "binary"},
                    "example": "(binary glTF 2.0: one closed mesh per tooth, nodes "
                    "tooth_NN, RAS+ mm)",
                },
            },
            "headers": {"ETag": {"schema": {"type": "string"}}},
        },
        304: {"description": "Not modified (If-None-Match matched the ETag)."},
        **problem_responses(401, 404, 409, 422),
    },
)
def get_ct_result(
    job_id: str,
    request: Request,
    format: Literal["json", "glb"] = Query(
        "json", description="json (per-tooth measurements) or glb (one closed mesh per tooth)."
    ),
    ctx: ServiceContext = Depends(get_ctx),
    principal: Principal = Depends(require_key),
) -> Response:
    return result_response(ctx, request, job_id, format, principal, "ct")


@router.delete(
    "/ct/{job_id}",
    operation_id="cancelCtJob",
    summary="Cancel a queued or running CT job; delete a finished one with its files",
    status_code=204,
    responses=delete_responses("job"),
)
def delete_ct(
    job_id: str, ctx: ServiceContext = Depends(get_ctx), principal: Principal = Depends(require_key)
) -> Response:
    """As `DELETE /v1/jobs/{id}`, for CT jobs."""
    return cancel_or_delete(ctx, job_id, principal, "ct")
