"""The FastAPI application: ``create_app(settings)``; uvicorn target ``toothseg.serve:app_factory``
(factory) for either mode."""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from starlette.middleware.gzip import GZipMiddleware
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from toothseg_jobs.maintenance import Maintenance
from toothseg_jobs.settings import ServiceSettings
from toothseg_jobs.storage import Storage
from toothseg_jobs.store import open_store
from toothseg_service.context import ServiceContext
from toothseg_service.context_cache import ContextCache
from toothseg_service.dispatch import PoolFactory, make_dispatcher
from toothseg_service.guard import RequestGuard
from toothseg_service.metrics import ServiceMetrics
from toothseg_service.problems import install_handlers
from toothseg_service.routes import (
    ct,
    health,
    jobs,
    meshes,
    metrics,
    reconstructions,
    viewer,
)
from toothseg_service.sweeper import Sweeper
from toothseg_service.waiting import JobWaiters

log = logging.getLogger("toothseg.service")

DESCRIPTION = """
Upload an intraoral scan (one jaw, STL/PLY/OBJ/OFF/GLB, millimetres); get the FDI label of
every vertex and face as Teeth3DS-compatible JSON or as a coloured GLB.

Flow: `POST /v1/jobs` (multipart) → 202 + `Location` → poll `GET /v1/jobs/{id}` until
`succeeded` → `GET /v1/jobs/{id}/result?format=json|glb`.

Interactive partition: `POST /v1/meshes` (multipart) → poll `GET /v1/meshes/{id}` → two clicks per
tooth with `POST /v1/meshes/{id}/partitions` → save with `PUT /v1/meshes/{id}/labels`.

CT / CBCT: `POST /v1/ct` (multipart: NIfTI, NRRD or a zip of a DICOM series) → poll
`GET /v1/ct/{id}` → `GET /v1/ct/{id}/result?format=glb|json` (one closed mesh per tooth,
node `tooth_NN`; per-tooth measurements in RAS+ mm).
Every error is RFC 9457 `application/problem+json`.
"""


class RequestMetrics:
    """Pure ASGI middleware counting requests by route template and status."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        status = [500]
        t0 = time.perf_counter()

        async def _send(msg: Message) -> None:
            if msg["type"] == "http.response.start":
                status[0] = int(msg["status"])
            await send(msg)

        try:
            await self.app(scope, receive, _send)
        finally:
            ctx: ServiceContext | None = getattr(scope["app"].state, "ctx", None)
            if ctx is not None:
                route = scope.get("route")
                name = getattr(route, "path", None) or "unmatched"
                ctx.metrics.requests.labels(scope["method"], name, str(status[0])).inc()
                ctx.metrics.latency.labels(name).observe(time.perf_counter() - t0)


def build_context(
    settings: ServiceSettings, pool_factory: PoolFactory | None = None
) -> ServiceContext:
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    store = open_store(settings.resolved_store_url, settings.redis_prefix)
    storage = Storage(settings.data_dir)
    return ServiceContext(
        settings=settings,
        store=store,
        storage=storage,
        dispatcher=make_dispatcher(settings, store, pool_factory),
        metrics=ServiceMetrics(store),
    )


def create_app(
    settings: ServiceSettings | None = None,
    start_workers: bool = True,
    pool_factory: PoolFactory | None = None,
) -> FastAPI:
    """The app.  ``start_workers=False`` builds it without starting pools or sweepers
    (OpenAPI export).

    In the embedded mode (no ``TOOTHSEG_BROKER_URL``) the worker processes run inside the
    API process; ``pool_factory(settings, store)`` makes their pool.  The launcher
    (:mod:`toothseg.serve`) passes :class:`toothseg_worker.pool.EmbeddedPool`.

    Raises
    ------
    ValueError
        Embedded mode with ``start_workers`` and no ``pool_factory``.
    """
    settings = settings or ServiceSettings()
    if settings.embedded and start_workers and pool_factory is None:
        raise ValueError(
            "the embedded mode runs its workers in this process: pass "
            "pool_factory=toothseg_worker.pool.EmbeddedPool (toothseg serve does)"
        )

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        ctx = build_context(settings, pool_factory if start_workers else None)
        app.state.ctx = ctx
        # Prefer: wait -- requests wait on events set by the store's terminal transitions
        waiters = app.state.job_waiters = JobWaiters(
            asyncio.get_running_loop(), settings.wait_recheck_s
        )
        unwatch = ctx.store.watch_terminal(waiters.notify)
        sweeper = Sweeper(ctx.store, ctx.storage, settings.sweep_interval_s)
        # the API's own reaper (by heartbeat) and callback pump, in both modes: jobs of dead
        # workers never stay running, callbacks are sent even when no worker is alive
        maintenance = Maintenance(ctx.store, settings, resubmit=ctx.dispatcher.submit)
        if start_workers:
            ctx.dispatcher.start()
            sweeper.start()
            maintenance.start()
        log.info(
            "toothseg service ready: mode=%s store=%s data_dir=%s workers=%s",
            ctx.dispatcher.mode,
            ctx.store.kind,
            settings.data_dir,
            settings.workers if settings.embedded else "celery",
        )
        try:
            yield
        finally:
            waiters.release_all()
            unwatch()
            if start_workers:
                maintenance.stop()
                sweeper.stop()
                ctx.dispatcher.stop()
            ctx.store.close()

    from toothseg import __version__

    app = FastAPI(
        title="ToothSeg",
        version=__version__,
        summary="Tooth segmentation of intraoral scans over HTTP",
        description=DESCRIPTION,
        lifespan=lifespan,
        openapi_tags=[
            {"name": "jobs", "description": "Submit scans and fetch their labels."},
            {
                "name": "meshes",
                "description": "Interactive partition: upload a scan once, then cut teeth off "
                "with two clicks each.",
            },
            {
                "name": "ct",
                "description": "CT / CBCT volumes: every tooth, crown and root, as its own "
                "closed mesh.",
            },
            {
                "name": "reconstructions",
                "description": "A CT volume and an intraoral scan: complete teeth (the scan's "
                "crown, the CT's root) in the scan's frame.",
            },
            {"name": "health", "description": "Liveness, readiness and Prometheus metrics."},
        ],
    )
    install_handlers(app)
    app.state.partition_contexts = ContextCache()
    app.include_router(jobs.router)
    app.include_router(meshes.router)
    app.include_router(ct.router)
    app.include_router(reconstructions.router)
    app.include_router(health.router)
    app.include_router(metrics.router)
    app.include_router(
        viewer.router
    )  # the static page at /viewer (public; its API calls carry the key)
    app.add_middleware(GZipMiddleware, minimum_size=1024)
    app.add_middleware(RequestGuard, settings=settings)  # auth + body limits before any route runs
    app.add_middleware(RequestMetrics)
    _finish_openapi(app, bearer=settings.auth_enabled)
    return app


_METHODS = ("get", "put", "post", "delete", "patch", "head", "options")


def finish_openapi(schema: dict[str, Any], bearer: bool) -> dict[str, Any]:
    """Make FastAPI's document what generated clients need (in place; returns it).

    - Every error response (4xx, 5xx) is ``application/problem+json`` with the ``Problem``
      schema (except the 503 of ``/readyz``, which is its ``Health`` document), and every operation
      that takes parameters or a body documents its 422 as a
      ``Problem`` (``validation-error``): FastAPI's ``HTTPValidationError`` is gone.
    - The named document schemas (``ResultDocument``, ``SavedLabels``, ``CTResultDocument``) are
      in the components.
    - With ``bearer``, the ``/v1/`` operations require ``bearerAuth``.
    """
    from toothseg_jobs.problems import PROBLEM_MEDIA_TYPE, problem
    from toothseg_service.ct_schemas import CTResultDocument
    from toothseg_service.recon_schemas import ReconstructionResultDocument
    from toothseg_service.schemas import Problem, ResultDocument, SavedLabels, ValidationIssue

    components = schema.setdefault("components", {})
    schemas = components.setdefault("schemas", {})
    for model in (
        Problem,
        ValidationIssue,
        ResultDocument,
        SavedLabels,
        CTResultDocument,
        ReconstructionResultDocument,
    ):
        js = model.model_json_schema(
            ref_template="#/components/schemas/{model}", mode="serialization"
        )
        for name, sub in js.pop("$defs", {}).items():
            schemas.setdefault(name, sub)
        schemas[model.__name__] = js
    for name in ("HTTPValidationError", "ValidationError"):
        schemas.pop(name, None)
    ref = {"$ref": "#/components/schemas/Problem"}
    for path, ops in schema.get("paths", {}).items():
        for method, op in ops.items():
            if method not in _METHODS:
                continue
            responses = op.setdefault("responses", {})
            if (op.get("parameters") or op.get("requestBody")) and "422" not in responses:
                responses["422"] = {"description": "Unprocessable Content"}
            for code, resp in responses.items():
                if not (code[:1] in ("4", "5") and code[1:].isdigit()):
                    continue
                content = resp.get("content") or {}
                refs = {str((m.get("schema") or {}).get("$ref", "")) for m in content.values()} - {
                    ""
                }
                refs -= {"#/components/schemas/Problem", "#/components/schemas/HTTPValidationError"}
                if refs:
                    continue  # a documented non-problem answer (the 503 of /readyz is its Health)
                example = None
                for media in content.values():
                    example = example or media.get("example")
                if example is None:
                    example = problem(
                        int(code),
                        "jaw: must be one of auto, upper, lower" if code == "422" else "see detail",
                        instance=path,
                    )
                resp["content"] = {PROBLEM_MEDIA_TYPE: {"schema": dict(ref), "example": example}}
            if bearer and path.startswith("/v1/"):
                op["security"] = [{"bearerAuth": []}]
    if bearer:
        components.setdefault("securitySchemes", {})["bearerAuth"] = {
            "type": "http",
            "scheme": "bearer",
            "description": "API key (when the server runs with TOOTHSEG_AUTH_ENABLED=true).",
        }
    return schema


def _finish_openapi(app: FastAPI, bearer: bool) -> None:
    base = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema:
            return app.openapi_schema
        app.openapi_schema = finish_openapi(base(), bearer)
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
