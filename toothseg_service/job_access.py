"""Reading, waiting on, serving and cancelling jobs: the logic behind the ``/v1/jobs``,
``/v1/meshes``, ``/v1/ct`` and ``/v1/reconstructions`` routes that is not the upload (that is
:mod:`toothseg_service.admission`)."""

from __future__ import annotations

import gzip
import re
import time
from typing import Any

from fastapi import Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, JSONResponse

from toothseg_jobs.problems import ProblemError
from toothseg_jobs.storage import FILE_EXTENSIONS, MEDIA_TYPES
from toothseg_jobs.views import public_job
from toothseg_service.auth import Principal
from toothseg_service.context import ServiceContext
from toothseg_service.schemas import Job
from toothseg_service.waiting import JobWaiters, preferred_wait

#: the form of a job id (anything else is answered "not found" without a store lookup)
ID_RE = re.compile(r"^[0-9a-f]{24}$")


def base_url(ctx: ServiceContext) -> str:
    """The public URL prefix of the links in answers ('' when the service is not told one)."""
    return (ctx.settings.public_url or "").rstrip("/")


def job_response(
    doc: dict[str, Any], status: int = 200, headers: dict[str, str] | None = None
) -> JSONResponse:
    """A public job document as validated by :class:`~toothseg_service.schemas.Job`."""
    return JSONResponse(
        Job.model_validate(doc).model_dump(mode="json"), status_code=status, headers=headers
    )


def owned_job(
    ctx: ServiceContext, job_id: str, principal: Principal, kind: str | None = None
) -> dict[str, Any]:
    """The job, if it exists and ``principal`` may see it (and, given ``kind``, it is of that
    kind: ``/v1/ct/{id}`` finds CT jobs only); 404 otherwise (another tenant's job is
    indistinguishable from a job that does not exist)."""
    job = ctx.store.get(job_id) if ID_RE.match(job_id) else None
    if job is None or not principal.owns(job):
        raise ProblemError(404, f"no job {job_id}", code="job-not-found")
    if kind is not None and job.get("kind", "segment") != kind:
        raise ProblemError(404, f"no {kind} job {job_id}", code="job-not-found")
    return job


async def wait_for_job(
    request: Request, ctx: ServiceContext, job: dict[str, Any]
) -> tuple[dict[str, Any] | None, dict[str, str]]:
    """Honour ``Prefer: wait=N``: the job once terminal, or after N s
    (:mod:`toothseg_service.waiting`).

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


def polled_job_response(
    ctx: ServiceContext, waited: dict[str, Any], extra: dict[str, str]
) -> JSONResponse:
    """200 with a polled job (or mesh): ``Vary: Prefer``, ``Retry-After`` until terminal."""
    headers = {"Vary": "Prefer", **extra}
    if waited["state"] in ("queued", "running"):
        headers["Retry-After"] = str(ctx.settings.retry_after_s)
    return job_response(public_job(waited, base_url(ctx)), 200, headers)


def job_page(
    ctx: ServiceContext, principal: Principal, limit: int, cursor: str | None, state: str | None
) -> dict[str, Any]:
    """One page of the jobs ``principal`` may see (every tenant's for an admin), newest first."""
    limit = min(limit, ctx.settings.list_page_max)
    jobs, nxt = ctx.store.page(
        limit, cursor, state, principal=None if principal.admin else principal.id
    )
    base = base_url(ctx)
    links = {
        "self": f"{base}/v1/jobs?limit={limit}"
        + (f"&cursor={cursor}" if cursor else "")
        + (f"&state={state}" if state else "")
    }
    if nxt:
        links["next"] = f"{base}/v1/jobs?limit={limit}&cursor={nxt}" + (
            f"&state={state}" if state else ""
        )
    return {"items": [public_job(j, base) for j in jobs], "next_cursor": nxt, "links": links}


def etag_matches(header: str | None, etag: str) -> bool:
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


def accepts_gzip(header: str | None) -> bool:
    """Whether an ``Accept-Encoding`` header admits gzip (``gzip`` or ``*`` with q > 0)."""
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


def result_response(
    ctx: ServiceContext,
    request: Request,
    job_id: str,
    format: str,
    principal: Principal,
    kind: str | None = None,
) -> Response:
    """The ``format`` result file of a succeeded job (of ``kind``, if given): ETag /
    If-None-Match (304), gzip on ``Accept-Encoding: gzip`` (compressed once, kept beside the
    file), 409 while not finished."""
    job = owned_job(ctx, job_id, principal, kind)
    if job["state"] != "succeeded":
        extra: dict[str, Any] = {"state": job["state"]}
        if job["state"] == "failed" and job.get("error"):
            extra["job_error"] = job["error"]
        raise ProblemError(
            409,
            f"the job is {job['state']}; "
            + (
                "its result is not ready"
                if job["state"] in ("queued", "running")
                else "it has no result"
            ),
            code="job-not-finished"
            if job["state"] in ("queued", "running")
            else "job-has-no-result",
            headers={"Retry-After": str(ctx.settings.retry_after_s)}
            if job["state"] in ("queued", "running")
            else None,
            **extra,
        )
    files = (job.get("result") or {}).get("files", {})
    if format not in files:
        raise ProblemError(
            404, f"the job was submitted without the {format!r} format", code="format-not-requested"
        )
    sha = files[format]["sha256"]
    path = ctx.storage.result_path(job_id, format)
    if not path.exists():
        raise ProblemError(
            404, f"the {format} result of job {job_id} is gone (expired?)", code="result-gone"
        )
    cache = {"Cache-Control": "private, no-cache", "Vary": "Accept-Encoding"}
    use_gzip = accepts_gzip(request.headers.get("accept-encoding"))
    etag = f'W/"{sha}-gzip"' if use_gzip else f'"{sha}"'
    if etag_matches(request.headers.get("if-none-match"), etag):
        return Response(status_code=304, headers={"ETag": etag, **cache})
    filename = f"{job_id}.{FILE_EXTENSIONS[format]}"
    if use_gzip:
        gz = path.with_name(path.name + ".gz")
        if not gz.exists():
            ctx.storage.write_atomic(gz, gzip.compress(path.read_bytes(), compresslevel=6, mtime=0))
        return FileResponse(
            gz,
            media_type=MEDIA_TYPES[format],
            filename=filename,
            headers={"ETag": etag, "Content-Encoding": "gzip", **cache},
        )
    return FileResponse(
        path, media_type=MEDIA_TYPES[format], filename=filename, headers={"ETag": etag, **cache}
    )


def cancel_or_delete(
    ctx: ServiceContext, job_id: str, principal: Principal, kind: str | None = None
) -> Response:
    """``DELETE`` of a job (of ``kind``, if given): cancel a queued one (200), ask a running one
    to stop (202), delete a finished one with its files (204); a canceled one answers 200
    again (idempotent)."""
    job = owned_job(ctx, job_id, principal, kind)
    store = ctx.store
    now = time.time()
    if job["state"] == "queued":
        done = store.update(
            job_id,
            {
                "state": "canceled",
                "finished_at": now,
                "updated_at": now,
                "expires_at": now + float(job.get("ttl_s") or ctx.settings.result_ttl_s),
            },
            expect_states=("queued",),
        )
        if done is not None:
            ctx.storage.delete_scan(job_id)
            return job_response(public_job(done, base_url(ctx)), 200)
        job = owned_job(ctx, job_id, principal, kind)
    if job["state"] == "running":
        done = store.update(
            job_id, {"cancel_requested": True, "updated_at": now}, expect_states=("running",)
        )
        if done is not None:
            return job_response(public_job(done, base_url(ctx)), 202)
        job = owned_job(ctx, job_id, principal, kind)
    if job["state"] == "canceled":
        # nothing left to delete (no scan, no results); the record expires with its TTL, so a
        # DELETE retried after a lost 200 gets the same answer instead of a 404
        return job_response(public_job(job, base_url(ctx)), 200)
    if job["state"] in ("succeeded", "failed"):
        store.delete(job_id)
        ctx.storage.delete_job_files(job_id)
        return Response(status_code=204)
    raise ProblemError(409, f"the job is {job['state']}; try again", code="conflict")
