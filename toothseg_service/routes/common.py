"""Helpers shared by the route modules: the auth dependency and the OpenAPI fragments
(problem responses, upload body, ``Idempotency-Key`` and ``Prefer: wait=N``)."""

from __future__ import annotations

import copy
from typing import Any

from fastapi import Depends, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse

from toothseg_jobs.problems import PROBLEM_MEDIA_TYPE, ProblemError, problem
from toothseg_service.admission import JAWS
from toothseg_service.auth import ANONYMOUS, Principal, principal_of
from toothseg_service.context import ServiceContext, get_ctx
from toothseg_service.job_access import owned_job, polled_job_response, wait_for_job
from toothseg_service.schemas import Job, Problem
from toothseg_service.waiting import MAX_WAIT_S

_EXAMPLE_DETAIL = {
    401: "missing bearer token: send 'Authorization: Bearer <api key>'",
    404: "no job 18f0b6ad6958a3fb0331592b",
    409: "the job is running; its result is not ready",
    413: "request body exceeds the server's limit of 209715200 bytes",
    415: "unsupported file type '.docx'; send STL, PLY, OBJ, OFF or GLB",
    422: "jaw: must be one of auto, upper, lower",
    503: "the queue is full (100 jobs waiting); retry later",
}


#: the multipart body of ``POST /v1/jobs``
SUBMIT_BODY = {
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
                        "description": "The scan: STL, PLY, OBJ, OFF or GLB, in millimetres.",
                    },
                    "jaw": {"type": "string", "enum": list(JAWS), "default": "auto"},
                    "formats": {
                        "type": "string",
                        "default": "json,glb",
                        "description": "Comma separated result formats to produce: json, glb.",
                        "example": "json,glb",
                    },
                    "callback_url": {
                        "type": "string",
                        "format": "uri",
                        "description": "POSTed the job when it finishes (host must be in the "
                        "allowlist); signed with X-ToothSeg-Signature: sha256=HMAC(secret, "
                        "timestamp + '.' + body), X-ToothSeg-Timestamp: timestamp.",
                    },
                    "missing_teeth": {
                        "type": "string",
                        "description": "Hint: comma separated FDI numbers known to be absent "
                        "(11-18, 21-28, "
                        "31-38, 41-48). The numbering does not use them; a scan that "
                        "contradicts the hint "
                        "gets a warning in the result (`warnings`), not a silent override.",
                        "example": "18,28",
                    },
                    "dentition": {
                        "type": "string",
                        "enum": ["permanent", "mixed"],
                        "description": "Hint: `mixed` for a child's mixed dentition (second / "
                        "third molars "
                        "improbable; deciduous molars numbered 4 and 5 as the annotations do).",
                    },
                },
            },
            "encoding": {"file": {"contentType": "application/octet-stream"}},
        }
    },
}


def _mesh_body() -> dict[str, Any]:
    """The multipart body of POST /v1/jobs without ``formats`` (a mesh has no result files)."""
    body: dict[str, Any] = copy.deepcopy(SUBMIT_BODY)
    props = body["content"]["multipart/form-data"]["schema"]["properties"]
    props.pop("formats")
    props["jaw"]["description"] = "Jaw for the automatic segmentation that suggests FDI numbers."
    return body


#: the multipart body of ``POST /v1/meshes``
MESH_BODY = _mesh_body()


def prefer_parameter(thing: str) -> dict[str, Any]:
    """OpenAPI of the ``Prefer: wait=N`` header (RFC 7240) of the routes that can wait."""
    return {
        "name": "Prefer",
        "in": "header",
        "required": False,
        "schema": {"type": "string"},
        "description": f"`wait=N` (seconds, at most {MAX_WAIT_S}; larger values are capped): "
        f"answer as soon as the {thing} is terminal (succeeded, failed or canceled), or after N "
        "seconds with its current "
        "state. The answer then carries `Preference-Applied: wait=N`. Other preferences "
        "are ignored.",
        "example": "wait=30",
    }


def waited_headers() -> dict[str, Any]:
    """OpenAPI headers of an answer that may have waited."""
    return {
        "Preference-Applied": {
            "schema": {"type": "string"},
            "description": "`wait=N` when the request's `Prefer: wait=N` was honoured (N capped "
            "at 60).",
        },
    }


def problem_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    out: dict[int | str, dict[str, Any]] = {}
    for c in codes:
        out[c] = {
            "model": Problem,
            "description": problem(c, "")["title"],
            "content": {
                PROBLEM_MEDIA_TYPE: {
                    "schema": {"$ref": "#/components/schemas/Problem"},
                    "example": problem(c, _EXAMPLE_DETAIL.get(c, "see detail")),
                }
            },
        }
    return out


def idempotency_parameter(thing: str, example: str) -> dict[str, Any]:
    """OpenAPI of the ``Idempotency-Key`` header every upload route takes (see
    ``accept_upload``).
    """
    return {
        "name": "Idempotency-Key",
        "in": "header",
        "required": False,
        "schema": {"type": "string", "maxLength": 255},
        "description": f"Same key + same payload returns the same {thing}; a different payload "
        "gets 422.",
        "example": example,
    }


def accepted_headers(thing: str) -> dict[str, Any]:
    """OpenAPI headers of an upload route's 202 answer."""
    return {
        "Location": {"schema": {"type": "string"}, "description": f"The {thing}'s URL."},
        "Retry-After": {
            "schema": {"type": "integer"},
            "description": "Seconds until a poll is useful.",
        },
    }


def require_key(request: Request, ctx: ServiceContext = Depends(get_ctx)) -> Principal:
    """Dependency: the caller's principal (401 unless a valid key is sent, when auth is on)."""
    return principal_of(request, ctx.settings)


def require_key_unless_open(request: Request, ctx: ServiceContext = Depends(get_ctx)) -> Principal:
    if ctx.settings.open_health:
        return Principal(ANONYMOUS)
    return principal_of(request, ctx.settings)


def submit_responses(thing: str, content: dict[str, Any], next_step: str) -> dict[int | str, Any]:
    """OpenAPI answers of a volume upload route (``POST /v1/ct``, ``POST
    /v1/reconstructions``): 201 after ``Prefer: wait=N`` and 202 (the problems are the
    route's own)."""
    return {
        201: {
            "model": Job,
            "description": "With `Prefer: wait=N`: the job reached a terminal state within "
            "N seconds.",
            "content": content,
            "headers": {"Location": accepted_headers(thing)["Location"], **waited_headers()},
        },
        202: {
            "description": "Accepted; poll the Location (or wait with `Prefer: wait=N`), then "
            + next_step,
            "content": content,
            "headers": {**accepted_headers(thing), **waited_headers()},
        },
    }


def get_responses(thing: str, content: dict[str, Any]) -> dict[int | str, Any]:
    """OpenAPI answers of ``GET /v1/<collection>/{id}`` of a job kind with its own routes."""
    return {
        200: {
            "content": content,
            "description": f"The {thing} (with `Prefer: wait=N`: once terminal, or after N "
            "seconds).",
            "headers": waited_headers(),
        },
        **problem_responses(401, 404, 422),
    }


def delete_responses(thing: str) -> dict[int | str, Any]:
    """OpenAPI answers of ``DELETE /v1/<collection>/{id}`` of a job kind with its own routes."""
    return {
        200: {"model": Job, "description": "A queued job was canceled."},
        202: {
            "model": Job,
            "description": f"A running {thing} will stop at its next stage boundary.",
        },
        204: {"description": "The finished job and its files were deleted."},
        **problem_responses(401, 404),
    }


async def polled_kind_job(
    request: Request, ctx: ServiceContext, job_id: str, principal: Principal, kind: str
) -> JSONResponse:
    """``GET /v1/<collection>/{id}`` of a job of ``kind``: the job (404 unless the caller owns
    one of that kind), after ``Prefer: wait=N``."""
    job = await run_in_threadpool(owned_job, ctx, job_id, principal, kind)
    waited, extra = await wait_for_job(request, ctx, job)
    if waited is None:
        raise ProblemError(404, f"no {kind} job {job_id}", code="job-not-found")
    return polled_job_response(ctx, waited, extra)
