"""The app's exception handlers: every error becomes a problem+json answer
(the documents themselves are built by :mod:`toothseg_jobs.problems`)."""

from __future__ import annotations

import logging
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from toothseg_jobs.problems import PROBLEM_MEDIA_TYPE, ProblemError, problem

log = logging.getLogger("toothseg.service")


def problem_response(
    doc: dict[str, Any], headers: dict[str, str] | None = None, instance: str | None = None
) -> JSONResponse:
    if instance and "instance" not in doc:
        doc = {**doc, "instance": instance}
    return JSONResponse(
        doc, status_code=int(doc["status"]), headers=headers, media_type=PROBLEM_MEDIA_TYPE
    )


def _flat_routes(routes: Any) -> Any:
    for route in routes:
        # FastAPI >= 0.16x wraps included routers; their routes are the "effective candidates"
        inner = getattr(route, "_effective_candidates", None)
        if inner is not None:
            yield from inner
        else:
            yield route


def allowed_methods(request: Request) -> list[str]:
    """Every method some route of the app answers on the request's path (for ``Allow``)."""
    path = request.url.path
    methods: set[str] = set()
    for route in _flat_routes(request.app.router.routes):
        regex = getattr(route, "path_regex", None)
        if regex is not None and regex.match(path):
            methods |= set(getattr(route, "methods", None) or ())
    if "GET" in methods:
        methods.add("HEAD")
    return sorted(methods)


def install_handlers(app: FastAPI) -> None:
    """Make every error — routing, validation, ours, unhandled — a problem+json answer."""

    @app.exception_handler(ProblemError)
    async def _ours(request: Request, exc: ProblemError) -> JSONResponse:
        return problem_response(exc.doc, exc.headers, request.url.path)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        detail = exc.detail if isinstance(exc.detail, str) else HTTPStatus(exc.status_code).phrase
        if exc.status_code == 404 and detail == "Not Found":
            detail = f"no route {request.method} {request.url.path}"
        headers = dict(exc.headers or {})
        if exc.status_code == 405:
            allowed = allowed_methods(request)
            detail = (
                f"{request.method} is not allowed on {request.url.path}; allowed: "
                f"{', '.join(allowed)}"
            )
            headers["Allow"] = ", ".join(allowed)
        return problem_response(problem(exc.status_code, detail), headers, request.url.path)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [
            {
                "loc": [str(p) for p in e.get("loc", ())],
                "msg": str(e.get("msg", "")),
                "type": str(e.get("type", "")),
            }
            for e in exc.errors()
        ]
        detail = "; ".join(f"{'.'.join(e['loc'])}: {e['msg']}" for e in errors) or "invalid request"
        return problem_response(problem(422, detail, errors=errors), None, request.url.path)

    @app.exception_handler(Exception)
    async def _unhandled(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return problem_response(
            problem(500, "internal server error; the incident was logged"), None, request.url.path
        )
