"""Helpers shared by the route modules: auth dependency and OpenAPI problem responses."""

from __future__ import annotations

from typing import Any

from fastapi import Depends, Request

from toothseg_jobs.problems import PROBLEM_MEDIA_TYPE, problem
from toothseg_service.auth import ANONYMOUS, Principal, principal_of
from toothseg_service.context import ServiceContext, get_ctx
from toothseg_service.schemas import Problem

_EXAMPLE_DETAIL = {
    401: "missing bearer token: send 'Authorization: Bearer <api key>'",
    404: "no job 18f0b6ad6958a3fb0331592b",
    409: "the job is running; its result is not ready",
    413: "request body exceeds the server's limit of 209715200 bytes",
    415: "unsupported file type '.docx'; send STL, PLY, OBJ, OFF or GLB",
    422: "jaw: must be one of auto, upper, lower",
    503: "the queue is full (100 jobs waiting); retry later",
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
    """OpenAPI of the ``Idempotency-Key`` header every upload route takes (see ``accept_upload``)."""
    return {
        "name": "Idempotency-Key",
        "in": "header",
        "required": False,
        "schema": {"type": "string", "maxLength": 255},
        "description": f"Same key + same payload returns the same {thing}; a different payload gets 422.",
        "example": example,
    }


def accepted_headers(thing: str) -> dict[str, Any]:
    """OpenAPI headers of an upload route's 202 answer."""
    return {
        "Location": {"schema": {"type": "string"}, "description": f"The {thing}'s URL."},
        "Retry-After": {"schema": {"type": "integer"}, "description": "Seconds until a poll is useful."},
    }


def require_key(request: Request, ctx: ServiceContext = Depends(get_ctx)) -> Principal:
    """Dependency: the caller's principal (401 unless a valid key is sent, when auth is on)."""
    return principal_of(request, ctx.settings)


def require_key_unless_open(request: Request, ctx: ServiceContext = Depends(get_ctx)) -> Principal:
    if ctx.settings.open_health:
        return Principal(ANONYMOUS)
    return principal_of(request, ctx.settings)
