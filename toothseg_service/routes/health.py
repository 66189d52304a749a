"""/livez and /readyz."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends
from fastapi.responses import JSONResponse

from toothseg_service.context import ServiceContext, get_ctx
from toothseg_service.routes.common import require_key_unless_open
from toothseg_service.schemas import Health

router = APIRouter(tags=["health"], dependencies=[Depends(require_key_unless_open)])


@router.get(
    "/livez",
    response_model=Health,
    operation_id="getLiveness",
    summary="Liveness: the process answers",
)
def livez() -> dict[str, Any]:
    """Checks nothing but the process itself."""
    return {"status": "ok", "checks": {}}


@router.get(
    "/readyz",
    response_model=Health,
    operation_id="getReadiness",
    summary="Readiness: model loaded, queue reachable, storage writable, a worker alive",
    responses={503: {"model": Health, "description": "Not ready; `checks` says why."}},
)
def readyz(ctx: ServiceContext = Depends(get_ctx)) -> JSONResponse:
    checks: dict[str, dict[str, Any]] = {}
    try:
        checks["queue"] = {"ok": True, "detail": ctx.dispatcher.queue_check()}
    except Exception as exc:
        checks["queue"] = {"ok": False, "detail": f"queue unreachable: {type(exc).__name__}: {exc}"}
    try:
        ctx.storage.check_writable()
        checks["storage"] = {"ok": True, "detail": "writable"}
    except OSError as exc:  # no paths in the answer: /readyz may be open to anyone
        checks["storage"] = {
            "ok": False,
            "detail": f"storage not writable: {exc.strerror or type(exc).__name__}",
        }
    try:
        workers = ctx.store.workers()
        store_ok = True
    except Exception as exc:
        workers, store_ok = [], False
        checks["store"] = {
            "ok": False,
            "detail": f"job store unreachable: {type(exc).__name__}: {exc}",
        }
    local = ctx.dispatcher.local_workers()
    if local is not None:
        # embedded: the heartbeats must be backed by live child processes of this server
        alive = workers if local > 0 else []
    else:
        alive = workers
    if alive:
        checks["workers"] = {"ok": True, "detail": f"{len(alive)} alive"}
    else:
        checks["workers"] = {
            "ok": False,
            "detail": "no worker alive"
            + (
                " (TOOTHSEG_WORKERS=0)"
                if ctx.settings.embedded and ctx.settings.workers == 0
                else ""
            ),
        }
    loaded = [w for w in alive if w.get("model_loaded")]
    if loaded:
        checks["model"] = {"ok": True, "detail": f"loaded by {len(loaded)} worker(s)"}
    else:
        errs = sorted({str(w.get("model_error")) for w in alive if w.get("model_error")})
        checks["model"] = {
            "ok": False,
            "detail": ("model not loaded: " + "; ".join(errs))
            if errs
            else "no worker has loaded the model",
        }
    ok = store_ok and all(c["ok"] for c in checks.values())
    return JSONResponse(
        {"status": "ok" if ok else "unavailable", "checks": checks},
        status_code=200 if ok else 503,
        headers=None if ok else {"Retry-After": str(ctx.settings.retry_after_s)},
    )
