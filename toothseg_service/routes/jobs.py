"""/v1/jobs: submit, poll, list, fetch results, cancel / delete."""

from __future__ import annotations

import asyncio
import gzip
import hashlib
import json
import re
import time
from typing import Any, Literal

from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, JSONResponse

from toothseg_jobs.job import new_job
from toothseg_jobs.problems import ProblemError
from toothseg_jobs.storage import MEDIA_TYPES, RESULT_FORMATS
from toothseg_jobs.store import QueueFull, new_job_id
from toothseg_jobs.views import public_job
from toothseg_service.auth import Principal
from toothseg_service.context import ServiceContext, get_ctx
from toothseg_service.routes.common import (
    accepted_headers,
    idempotency_parameter,
    problem_responses,
    require_key,
)
from toothseg_service.schemas import Job, JobList
from toothseg_service.upload import Upload, parse_upload
from toothseg_service.waiting import MAX_WAIT_S, JobWaiters, preferred_wait

router = APIRouter(prefix="/v1", tags=["jobs"])

JAWS = ("auto", "upper", "lower")
ALLOWED_FIELDS = {"jaw", "formats", "callback_url", "missing_teeth", "dentition"}
#: form fields (besides ``file``) each kind of job takes
ALLOWED_FIELDS_OF_KIND = {"segment": ALLOWED_FIELDS, "mesh": {"jaw", "callback_url"}}
#: the collection each kind of job is submitted to (and found at)
COLLECTION_OF_KIND = {"segment": "jobs", "mesh": "meshes"}
_ID_RE = re.compile(r"^[0-9a-f]{24}$")
_IDEM_RE = re.compile(r"^[\x21-\x7e]{1,255}$")

_SUBMIT_BODY = {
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
                        "description": "POSTed the job when it finishes (host must be in the allowlist); "
                        "signed with X-ToothSeg-Signature: sha256=HMAC(secret, timestamp + '.' + body), "
                        "X-ToothSeg-Timestamp: timestamp.",
                    },
                    "missing_teeth": {
                        "type": "string",
                        "description": "Hint: comma separated FDI numbers known to be absent (11-18, 21-28, "
                        "31-38, 41-48). The numbering does not use them; a scan that contradicts the hint "
                        "gets a warning in the result (`warnings`), not a silent override.",
                        "example": "18,28",
                    },
                    "dentition": {
                        "type": "string",
                        "enum": ["permanent", "mixed"],
                        "description": "Hint: `mixed` for a child's mixed dentition (second / third molars "
                        "improbable; deciduous molars numbered 4 and 5 as the annotations do).",
                    },
                },
            },
            "encoding": {"file": {"contentType": "application/octet-stream"}},
        }
    },
}


def prefer_parameter(thing: str) -> dict[str, Any]:
    """OpenAPI of the ``Prefer: wait=N`` header (RFC 7240) of the routes that can wait."""
    return {
        "name": "Prefer",
        "in": "header",
        "required": False,
        "schema": {"type": "string"},
        "description": f"`wait=N` (seconds, at most {MAX_WAIT_S}; larger values are capped): answer as soon "
        f"as the {thing} is terminal (succeeded, failed or canceled), or after N seconds with its current "
        "state. The answer then carries `Preference-Applied: wait=N`. Other preferences are ignored.",
        "example": "wait=30",
    }


def waited_headers() -> dict[str, Any]:
    """OpenAPI headers of an answer that may have waited."""
    return {
        "Preference-Applied": {
            "schema": {"type": "string"},
            "description": "`wait=N` when the request's `Prefer: wait=N` was honoured (N capped at 60).",
        },
    }


async def wait_for_job(
    request: Request, ctx: ServiceContext, job: dict[str, Any]
) -> tuple[dict[str, Any] | None, dict[str, str]]:
    """Honour ``Prefer: wait=N``: the job once terminal, or after N s (:mod:`toothseg_service.waiting`).

    Returns the job as last read (None if it was deleted meanwhile) and the headers to add
    (``Preference-Applied`` when a wait was asked for, nothing otherwise).
    """
    wait = preferred_wait(request.headers.getlist("prefer"))
    if wait is None:
        return job, {}
    waiters: JobWaiters | None = getattr(request.app.state, "job_waiters", None)
    if waiters is None:  # app built without its lifespan: answer at once
        return job, {"Preference-Applied": "wait=0"}
    jid = job["id"]

    async def read() -> dict[str, Any] | None:
        return await run_in_threadpool(ctx.store.get, jid)

    waited = await waiters.wait_terminal(jid, float(wait), read, first=job)
    return waited, {"Preference-Applied": f"wait={wait}"}


def _base(ctx: ServiceContext) -> str:
    return (ctx.settings.public_url or "").rstrip("/")


def _json(doc: dict[str, Any], status: int = 200, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse(Job.model_validate(doc).model_dump(mode="json"), status_code=status, headers=headers)


def _get_job(ctx: ServiceContext, job_id: str, principal: Principal) -> dict[str, Any]:
    """The job, if it exists and ``principal`` may see it; 404 otherwise (another tenant's job
    is indistinguishable from a job that does not exist)."""
    job = ctx.store.get(job_id) if _ID_RE.match(job_id) else None
    if job is None or not principal.owns(job):
        raise ProblemError(404, f"no job {job_id}", code="job-not-found")
    return job


def _queue_full_problem(ctx: ServiceContext, queued: int) -> ProblemError:
    ctx.metrics.uploads.labels("queue_full").inc()
    return ProblemError(
        503,
        f"the queue is full ({queued} jobs waiting, limit {ctx.settings.max_queue_depth}); retry later",
        code="queue-full",
        headers={"Retry-After": str(ctx.settings.retry_after_s)},
        queue_depth=queued,
    )


def _queue_full(ctx: ServiceContext) -> None:
    """Early refusal before the body is read (a hint only: admission itself is atomic in
    :meth:`JobStore.create`)."""
    queued = ctx.store.counts().get("queued", 0)
    if queued >= ctx.settings.max_queue_depth:
        raise _queue_full_problem(ctx, queued)


def _one(up: Upload, name: str, default: str) -> str:
    vals = up.fields.get(name)
    if not vals:
        return default
    if len(vals) > 1 and name != "formats":
        raise ProblemError(422, f"field {name!r} given {len(vals)} times", code="validation-error")
    return vals[0].strip()


def _hints(up: Upload) -> tuple[list[int], str | None]:
    """The numbering hints of a segment upload (422 problem when malformed)."""
    from toothseg.auto.fdi import validate_hints
    from toothseg.errors import HintError

    raw = ",".join(v for v in up.fields.get("missing_teeth", []))
    dent = _one(up, "dentition", "") or None
    try:
        missing, dentition = validate_hints(raw, dent)
    except HintError as exc:
        raise ProblemError(422, str(exc), code="validation-error") from None
    return sorted(missing), dentition


def _validate_fields(ctx: ServiceContext, up: Upload, kind: str = "segment") -> tuple[str, list[str], str | None]:
    allowed = ALLOWED_FIELDS_OF_KIND[kind]
    unknown = sorted(set(up.fields) - allowed)
    if unknown:
        shown = ", ".join(
            f for f in ("file", "jaw", "formats", "callback_url", "missing_teeth", "dentition")
            if f == "file" or f in allowed
        )
        raise ProblemError(
            422, f"unknown form field(s) {', '.join(map(repr, unknown))}; allowed: {shown}",
            code="validation-error",
        )
    if up.path is None:
        raise ProblemError(422, "the scan is missing: send it as the multipart part 'file'", code="validation-error")
    if up.size == 0:
        raise ProblemError(422, "the uploaded file is empty", code="mesh-format")
    jaw = _one(up, "jaw", "auto").lower() or "auto"
    if jaw not in JAWS:
        raise ProblemError(422, f"jaw must be one of {', '.join(JAWS)}, got {jaw!r}", code="validation-error")
    formats: list[str] = []
    if kind == "mesh":  # a mesh job writes its partition context, no result files
        return jaw, formats, _callback(ctx, up)
    for raw in up.fields.get("formats", ["json,glb"]):
        for f in raw.split(","):
            f = f.strip().lower()
            if not f:
                continue
            if f not in RESULT_FORMATS:
                raise ProblemError(422, f"unknown result format {f!r}; use json and/or glb", code="validation-error")
            if f not in formats:
                formats.append(f)
    if not formats:
        formats = list(RESULT_FORMATS)
    return jaw, formats, _callback(ctx, up)


def _callback(ctx: ServiceContext, up: Upload) -> str | None:
    callback = _one(up, "callback_url", "") or None
    if callback is not None:
        from toothseg_jobs.callbacks import check_callback_url

        why = check_callback_url(callback, ctx.settings.callback_allowlist)
        if why:
            raise ProblemError(422, why, code="callback-not-allowed")
    return callback


def _extension(up: Upload) -> str:
    from toothseg.io.mesh_io import SUPPORTED_FORMATS

    name = (up.filename or "").lower()
    ext = name.rsplit(".", 1)[-1] if "." in name else ""
    if ext not in SUPPORTED_FORMATS:
        shown = f"'.{ext}'" if ext else "(no extension)"
        raise ProblemError(
            415,
            f"unsupported file type {shown} of {up.filename!r}; send "
            + ", ".join(f.upper() for f in SUPPORTED_FORMATS),
            code="unsupported-format",
        )
    return ext


def _inspect(path: str, ext: str, filename: str, max_faces: int) -> dict[str, Any]:
    """Format and triangle count of the upload, in bounded memory (:mod:`toothseg_service.sniff`);
    the worker parses it."""
    from toothseg_service.sniff import inspect_upload

    return inspect_upload(path, ext, filename, max_faces)


@router.post(
    "/jobs",
    status_code=202,
    response_model=Job,
    operation_id="submitJob",
    summary="Submit a scan for segmentation",
    openapi_extra={
        "requestBody": _SUBMIT_BODY,
        "parameters": [idempotency_parameter("job", "scan-2026-05-09-0001"), prefer_parameter("job")],
    },
    responses={
        201: {
            "model": Job,
            "description": "With `Prefer: wait=N`: the job reached a terminal state within N seconds "
            "(succeeded, failed with `error`, or canceled).",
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
    request: Request, ctx: ServiceContext = Depends(get_ctx), principal: Principal = Depends(require_key)
) -> JSONResponse:
    """Upload a scan (multipart) with optional `jaw`, `formats`, `callback_url` and the numbering
    hints `missing_teeth` and `dentition`."""
    return await accept_upload(request, ctx, principal, "segment")


async def accept_upload(request: Request, ctx: ServiceContext, principal: Principal, kind: str) -> JSONResponse:
    """Stream, check and queue an uploaded scan as a job of ``kind`` (``segment`` or ``mesh``):
    the whole of ``POST /v1/jobs`` and ``POST /v1/meshes`` (limits, Idempotency-Key, 202)."""
    settings = ctx.settings
    collection = COLLECTION_OF_KIND[kind]
    idem = request.headers.get("idempotency-key")
    if idem is not None and not _IDEM_RE.match(idem):
        raise ProblemError(422, "Idempotency-Key must be 1-255 visible ASCII characters", code="validation-error")
    if idem is None:
        await run_in_threadpool(_queue_full, ctx)
    up = await parse_upload(request, ctx.storage, settings.max_upload_bytes)
    try:
        ctx.metrics.upload_bytes.inc(up.size)
        jaw, formats, callback = _validate_fields(ctx, up, kind)
        missing, dentition = _hints(up) if kind == "segment" else ([], None)
        ext = _extension(up)
        assert up.path is not None
        summary = await run_in_threadpool(_inspect, str(up.path), ext, up.filename or f"upload.{ext}", settings.max_faces)
        payload: list[Any] = [up.sha256, jaw, formats, callback]
        if missing or dentition:  # (no hints: the same payload hash as before hints existed)
            payload += [missing, dentition]
        if kind != "segment":  # the same key on another collection is another payload
            payload.append(kind)
        payload_hash = hashlib.sha256(json.dumps(payload).encode()).hexdigest()
        job_id = new_job_id()
        headers = {"Retry-After": str(settings.retry_after_s)}
        if idem is not None:
            key = f"{principal.id}:{idem}"
            stored_hash, stored_id = await run_in_threadpool(
                ctx.store.idempotency_put, key, payload_hash, job_id, settings.result_ttl_s
            )
            if stored_id != job_id:
                if stored_hash != payload_hash:
                    raise ProblemError(
                        422,
                        "this Idempotency-Key was already used with a different payload",
                        code="idempotency-key-reused",
                        job_id=stored_id,
                    )
                existing = None
                for _ in range(40):  # the first request may still be creating it
                    existing = await run_in_threadpool(ctx.store.get, stored_id)
                    if existing is not None:
                        break
                    await asyncio.sleep(0.05)
                if existing is not None:
                    up.discard()
                    ctx.metrics.uploads.labels("replayed").inc()
                    headers.update(
                        Location=f"{_base(ctx)}/v1/{collection}/{stored_id}", **{"Idempotent-Replayed": "true"}
                    )
                    return await _answer_upload(request, ctx, existing, headers)
                await run_in_threadpool(ctx.store.idempotency_drop, key)
                stored_hash, stored_id = await run_in_threadpool(
                    ctx.store.idempotency_put, key, payload_hash, job_id, settings.result_ttl_s
                )
            try:
                await run_in_threadpool(_queue_full, ctx)
            except ProblemError:
                await run_in_threadpool(ctx.store.idempotency_drop, key)
                raise
        scan = ctx.storage.adopt_upload(up.path, job_id, ext)
        up.path = None
        job = new_job(
            job_id=job_id,
            kind=kind,
            principal=principal.id,
            scan_file=str(scan.relative_to(ctx.storage.root)),
            input={
                "filename": up.filename,
                "format": summary["format"],
                "bytes": up.size,
                "sha256": up.sha256,
                "n_vertices": summary["n_vertices"],
                "n_faces": summary["n_faces"],
            },
            ttl_s=settings.result_ttl_s,
            jaw=jaw,
            formats=formats,
            missing_teeth=missing,
            dentition=dentition,
            callback_url=callback,
            idempotency_key=idem,
        )
        try:
            await run_in_threadpool(ctx.store.create, job, settings.max_queue_depth)
        except QueueFull as full:
            ctx.storage.delete_job_files(job_id)
            if idem is not None:
                await run_in_threadpool(ctx.store.idempotency_drop, f"{principal.id}:{idem}")
            raise _queue_full_problem(ctx, full.queued) from None
        try:
            await run_in_threadpool(ctx.dispatcher.submit, job_id)
        except Exception as exc:
            await run_in_threadpool(ctx.store.delete, job_id)
            ctx.storage.delete_job_files(job_id)
            if idem is not None:
                await run_in_threadpool(ctx.store.idempotency_drop, f"{principal.id}:{idem}")
            raise ProblemError(
                503, f"the job queue is unreachable: {type(exc).__name__}", code="queue-unavailable",
                headers={"Retry-After": str(settings.retry_after_s)},
            ) from None
        ctx.metrics.uploads.labels("accepted").inc()
        headers["Location"] = f"{_base(ctx)}/v1/{collection}/{job_id}"
        up.discard()
        return await _answer_upload(request, ctx, job, headers)
    except ProblemError as exc:
        if exc.status != 503:
            ctx.metrics.uploads.labels("rejected").inc()
        raise
    finally:
        up.discard()


async def _answer_upload(
    request: Request, ctx: ServiceContext, job: dict[str, Any], headers: dict[str, str]
) -> JSONResponse:
    """202 with the queued job, or with ``Prefer: wait=N`` 201 once it is terminal (202 if it
    is still queued or running after N s)."""
    waited, extra = await wait_for_job(request, ctx, job)
    job = waited or job  # deleted while waiting (a DELETE of the finished job): the last state seen
    headers = {**headers, **extra}
    terminal = job["state"] in ("succeeded", "failed", "canceled")
    if terminal:
        headers.pop("Retry-After", None)
    return _json(public_job(job, _base(ctx)), 201 if terminal and extra else 202, headers)


@router.get(
    "/jobs",
    response_model=JobList,
    operation_id="listJobs",
    summary="List jobs, newest first (cursor pagination)",
    responses=problem_responses(401, 422),
)
def list_jobs(
    limit: int = Query(20, ge=1, le=1000, description="Page size (capped by the server's list_page_max)."),
    cursor: str | None = Query(None, pattern=r"^[0-9a-f]{24}$", description="next_cursor of the previous page."),
    state: Literal["queued", "running", "succeeded", "failed", "canceled"] | None = Query(None),
    ctx: ServiceContext = Depends(get_ctx),
    principal: Principal = Depends(require_key),
) -> dict[str, Any]:
    """Only the caller's own jobs (an admin key sees every tenant's)."""
    limit = min(limit, ctx.settings.list_page_max)
    jobs, nxt = ctx.store.page(limit, cursor, state, principal=None if principal.admin else principal.id)
    base = _base(ctx)
    links = {"self": f"{base}/v1/jobs?limit={limit}" + (f"&cursor={cursor}" if cursor else "") + (f"&state={state}" if state else "")}
    if nxt:
        links["next"] = f"{base}/v1/jobs?limit={limit}&cursor={nxt}" + (f"&state={state}" if state else "")
    return {"items": [public_job(j, base) for j in jobs], "next_cursor": nxt, "links": links}


@router.get(
    "/jobs/{job_id}",
    response_model=Job,
    operation_id="getJob",
    summary="Job state, progress, timings, repairs, error",
    openapi_extra={"parameters": [prefer_parameter("job")]},
    responses={
        200: {
            "description": "The job (with `Prefer: wait=N`: once terminal, or its state after N seconds).",
            "headers": {
                **waited_headers(),
                "Retry-After": {"schema": {"type": "integer"}, "description": "While queued or running."},
            },
        },
        **problem_responses(401, 404, 422),
    },
)
async def get_job(
    job_id: str, request: Request, ctx: ServiceContext = Depends(get_ctx), principal: Principal = Depends(require_key)
) -> JSONResponse:
    """`Prefer: wait=N` answers as soon as the job is terminal, or after N seconds; the wait
    holds no thread and no worker."""
    job = await run_in_threadpool(_get_job, ctx, job_id, principal)
    waited, extra = await wait_for_job(request, ctx, job)
    if waited is None:
        raise ProblemError(404, f"no job {job_id}", code="job-not-found")
    headers = {"Vary": "Prefer", **extra}
    if waited["state"] in ("queued", "running"):
        headers["Retry-After"] = str(ctx.settings.retry_after_s)
    return _json(public_job(waited, _base(ctx)), 200, headers)


def _etag_matches(header: str | None, etag: str) -> bool:
    """If-None-Match against the ETag of the representation being served (weak comparison):
    the gzip and the identity encodings have different tags and never match each other."""
    if not header:
        return False
    want = etag[2:] if etag.startswith("W/") else etag
    for tag in header.split(","):
        tag = tag.strip()
        if tag == "*":
            return True
        if tag.startswith("W/"):
            tag = tag[2:]
        if tag == want:
            return True
    return False


def _accepts_gzip(header: str | None) -> bool:
    for item in (header or "").split(","):
        name, _, params = item.strip().partition(";")
        if name.strip().lower() in ("gzip", "*"):
            q = params.strip()
            if q.startswith("q="):
                try:
                    return float(q[2:]) > 0
                except ValueError:
                    return False
            return True
    return False


@router.get(
    "/jobs/{job_id}/result",
    operation_id="getJobResult",
    summary="The segmentation as Teeth3DS JSON or GLB",
    response_class=Response,
    responses={
        200: {
            "description": "The result. `ETag` is the sha256 of the file; gzip on `Accept-Encoding: gzip`.",
            "content": {
                "application/json": {
                    "schema": {"$ref": "#/components/schemas/ResultDocument"},
                    "example": {"id_patient": "lower_jaw", "jaw": "lower", "labels": [0, 0, 31, 31],
                                "instances": [0, 0, 1, 1]},
                },
                "model/gltf-binary": {
                    "schema": {"type": "string", "format": "binary"},
                    "example": "(binary glTF 2.0: magic 'glTF', version 2)",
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
    format: Literal["json", "glb"] = Query("json", description="json (Teeth3DS labels) or glb (coloured mesh)."),
    ctx: ServiceContext = Depends(get_ctx),
    principal: Principal = Depends(require_key),
) -> Response:
    job = _get_job(ctx, job_id, principal)
    if job["state"] != "succeeded":
        extra: dict[str, Any] = {"state": job["state"]}
        if job["state"] == "failed" and job.get("error"):
            extra["job_error"] = job["error"]
        raise ProblemError(
            409,
            f"the job is {job['state']}; "
            + ("its result is not ready" if job["state"] in ("queued", "running") else "it has no result"),
            code="job-not-finished" if job["state"] in ("queued", "running") else "job-has-no-result",
            headers={"Retry-After": str(ctx.settings.retry_after_s)} if job["state"] in ("queued", "running") else None,
            **extra,
        )
    files = (job.get("result") or {}).get("files", {})
    if format not in files:
        raise ProblemError(404, f"the job was submitted without the {format!r} format", code="format-not-requested")
    sha = files[format]["sha256"]
    path = ctx.storage.result_path(job_id, format)
    if not path.exists():
        raise ProblemError(404, f"the {format} result of job {job_id} is gone (expired?)", code="result-gone")
    cache = {"Cache-Control": "private, no-cache", "Vary": "Accept-Encoding"}
    use_gzip = _accepts_gzip(request.headers.get("accept-encoding"))
    etag = f'W/"{sha}-gzip"' if use_gzip else f'"{sha}"'
    if _etag_matches(request.headers.get("if-none-match"), etag):
        return Response(status_code=304, headers={"ETag": etag, **cache})
    filename = f"{job_id}.{format}"
    if use_gzip:
        gz = path.with_name(path.name + ".gz")
        if not gz.exists():
            ctx.storage.write_atomic(gz, gzip.compress(path.read_bytes(), compresslevel=6, mtime=0))
        return FileResponse(
            gz, media_type=MEDIA_TYPES[format], filename=filename,
            headers={"ETag": etag, "Content-Encoding": "gzip", **cache},
        )
    return FileResponse(path, media_type=MEDIA_TYPES[format], filename=filename, headers={"ETag": etag, **cache})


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
    job = _get_job(ctx, job_id, principal)
    store = ctx.store
    now = time.time()
    if job["state"] == "queued":
        done = store.update(
            job_id,
            {"state": "canceled", "finished_at": now, "updated_at": now,
             "expires_at": now + float(job.get("ttl_s") or ctx.settings.result_ttl_s)},
            expect_states=("queued",),
        )
        if done is not None:
            ctx.storage.delete_scan(job_id)
            return _json(public_job(done, _base(ctx)), 200)
        job = _get_job(ctx, job_id, principal)
    if job["state"] == "running":
        done = store.update(job_id, {"cancel_requested": True, "updated_at": now}, expect_states=("running",))
        if done is not None:
            return _json(public_job(done, _base(ctx)), 202)
        job = _get_job(ctx, job_id, principal)
    if job["state"] == "canceled":
        # nothing left to delete (no scan, no results); the record expires with its TTL, so a
        # DELETE retried after a lost 200 gets the same answer instead of a 404
        return _json(public_job(job, _base(ctx)), 200)
    if job["state"] in ("succeeded", "failed"):
        store.delete(job_id)
        ctx.storage.delete_job_files(job_id)
        return Response(status_code=204)
    raise ProblemError(409, f"the job is {job['state']}; try again", code="conflict")
