"""/v1/reconstructions: a CT volume and an optical scan in, complete teeth out (issue 14,
``toothseg reconstruct``).

``POST /v1/reconstructions`` queues a job of ``kind: reconstruction`` through the same upload
path, store, queue and workers as ``POST /v1/ct`` (:func:`~toothseg_service.admission.
accept_upload`; the optical scan's own checks are :mod:`toothseg_service.reconstruction_upload`).
The worker runs :func:`toothseg.ct.complete.complete_teeth` and writes ``result.glb``,
``result.json`` and ``result.stl.zip``, served here (and at ``/v1/jobs/{id}/result``) by
the same result mechanism.
"""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.responses import JSONResponse

from toothseg_service.admission import accept_upload
from toothseg_service.auth import Principal
from toothseg_service.context import ServiceContext, get_ctx
from toothseg_service.job_access import cancel_or_delete, result_response
from toothseg_service.recon_schemas import _RECON_EXAMPLE, RECONSTRUCTION_JAWS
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

router = APIRouter(prefix="/v1", tags=["reconstructions"])

_KIND = "reconstruction"
_CONTENT = {"application/json": {"example": _RECON_EXAMPLE}}
_PROPS = SUBMIT_BODY["content"]["multipart/form-data"]["schema"]["properties"]  # type: ignore[index]

#: the multipart body of ``POST /v1/reconstructions``
RECONSTRUCTION_BODY = {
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
                        "description": "The CT / CBCT volume: NIfTI (.nii, .nii.gz), NRRD "
                        "(.nrrd, data attached) or a zip of one DICOM series (.zip).",
                    },
                    "optical": {
                        "type": "string",
                        "format": "binary",
                        "description": "The intraoral scan: STL, PLY, OBJ, OFF, GLB or VTP, in "
                        "millimetres. Exactly one of `optical` and `segmentation_job`.",
                    },
                    "segmentation_job": {
                        "type": "string",
                        "description": "Instead of `optical`: the id of a succeeded "
                        "segmentation job of this API key (submitted with the glb format); its "
                        "scan is the optical scan.",
                        "example": "18f0b6ad6958a3fb0331592b",
                    },
                    "jaw": {
                        "type": "string",
                        "enum": list(RECONSTRUCTION_JAWS),
                        "description": "The scanned jaw (default: the CT jaw that fits the scan "
                        "better).",
                    },
                    "landmarks": {
                        "type": "string",
                        "description": "Optional start of the registration, as JSON: "
                        '`{"pairs": [{"ct": [x, y, z], "optical": [x, y, z]}, ...]}` (at least '
                        "3 pairs; CT world RAS+ mm, optical scan mm).",
                    },
                    "formats": {
                        "type": "string",
                        "default": "json,glb,stl-zip",
                        "description": "Comma separated result formats: json, glb, stl-zip.",
                        "example": "json,glb,stl-zip",
                    },
                    "callback_url": _PROPS["callback_url"],
                },
            },
            "encoding": {
                "file": {"contentType": "application/octet-stream"},
                "optical": {"contentType": "application/octet-stream"},
            },
        }
    },
}


@router.post(
    "/reconstructions",
    status_code=202,
    response_model=Job,
    operation_id="submitReconstruction",
    summary="Upload a CT volume and an optical scan: complete teeth (optical crown, CT root) "
    "in the scan's frame",
    openapi_extra={
        "requestBody": RECONSTRUCTION_BODY,
        "parameters": [
            idempotency_parameter("reconstruction", "recon-2026-05-09-0001"),
            prefer_parameter("reconstruction"),
        ],
    },
    responses={
        **submit_responses(
            "reconstruction", _CONTENT, "download the GLB, the JSON and the STL zip."
        ),
        **problem_responses(400, 401, 404, 409, 413, 415, 422, 503),
    },
)
async def submit_reconstruction(
    request: Request,
    ctx: ServiceContext = Depends(get_ctx),
    principal: Principal = Depends(require_key),
) -> JSONResponse:
    """Upload a volume (`file`) and either an optical scan (`optical`) or the id of a
    succeeded segmentation job (`segmentation_job`), with optional `jaw`, `landmarks`,
    `formats` and `callback_url`.  The volume's header and the scan are checked at once (as
    for `POST /v1/ct` and `POST /v1/jobs`); a registration that fails its inlier test, a CT
    without teeth or a scan of the other jaw fail the job with a problem document."""
    return await accept_upload(request, ctx, principal, _KIND)


@router.get(
    "/reconstructions/{job_id}",
    response_model=Job,
    operation_id="getReconstruction",
    summary="Reconstruction state, progress per stage, timings, error",
    openapi_extra={"parameters": [prefer_parameter("reconstruction")]},
    responses=get_responses("reconstruction", _CONTENT),
)
async def get_reconstruction(
    job_id: str,
    request: Request,
    ctx: ServiceContext = Depends(get_ctx),
    principal: Principal = Depends(require_key),
) -> JSONResponse:
    return await polled_kind_job(request, ctx, job_id, principal, _KIND)


@router.get(
    "/reconstructions/{job_id}/result",
    operation_id="getReconstructionResult",
    summary="The complete teeth as GLB (nodes tooth_NN and gum) or a zip of STL files, or "
    "the registration and measurements as JSON",
    response_class=Response,
    responses={
        200: {
            "description": "The result. `ETag` is the sha256 of the file; gzip on "
            "`Accept-Encoding: gzip`.",
            "content": {
                "application/json": {
                    "schema": {"$ref": "#/components/schemas/ReconstructionResultDocument"},
                },
                "model/gltf-binary": {
                    "schema": {"type": "string", "format": "binary"},
                    "example": "(binary glTF 2.0 in the optical frame: one closed mesh per "
                    "tooth, nodes tooth_NN, and the gum, node gum)",
                },
                "application/zip": {
                    "schema": {"type": "string", "format": "binary"},
                    "example": "(zip of binary STL files tooth_NN.stl)",
                },
            },
            "headers": {"ETag": {"schema": {"type": "string"}}},
        },
        304: {"description": "Not modified (If-None-Match matched the ETag)."},
        **problem_responses(401, 404, 409, 422),
    },
)
def get_reconstruction_result(
    job_id: str,
    request: Request,
    format: Literal["json", "glb", "stl-zip"] = Query(
        "json",
        description="json (registration, per-tooth measurements), glb (teeth and gum) or "
        "stl-zip (one STL per tooth).",
    ),
    ctx: ServiceContext = Depends(get_ctx),
    principal: Principal = Depends(require_key),
) -> Response:
    return result_response(ctx, request, job_id, format, principal, _KIND)


@router.delete(
    "/reconstructions/{job_id}",
    operation_id="cancelReconstruction",
    summary="Cancel a queued or running reconstruction; delete a finished one with its files",
    status_code=204,
    responses=delete_responses("reconstruction"),
)
def delete_reconstruction(
    job_id: str, ctx: ServiceContext = Depends(get_ctx), principal: Principal = Depends(require_key)
) -> Response:
    """As `DELETE /v1/jobs/{id}`, for reconstructions."""
    return cancel_or_delete(ctx, job_id, principal, _KIND)
