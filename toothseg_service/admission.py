"""Admission of an uploaded scan as a job: form fields, hints, callback URL, format sniff,
``Idempotency-Key``, queue limits, then the store and the dispatcher.

:func:`accept_upload` is the whole of ``POST /v1/jobs``, ``POST /v1/meshes``, ``POST /v1/ct``
(a CT volume: its fields and header checks are :mod:`toothseg_service.volume_upload`) and
``POST /v1/reconstructions`` (a volume and an optical scan:
:mod:`toothseg_service.reconstruction_upload`); the routes only declare them.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import re
from typing import Any

from fastapi import Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse

from toothseg_jobs.job import new_job
from toothseg_jobs.problems import ProblemError
from toothseg_jobs.settings import ServiceSettings
from toothseg_jobs.storage import RECONSTRUCTION_FORMATS, RESULT_FORMATS
from toothseg_jobs.store import QueueFull, new_job_id
from toothseg_jobs.views import public_job
from toothseg_service.auth import Principal
from toothseg_service.context import ServiceContext
from toothseg_service.job_access import base_url, job_response, wait_for_job
from toothseg_service.upload import Upload, parse_upload

JAWS = ("auto", "upper", "lower")
ALLOWED_FIELDS = {"jaw", "formats", "callback_url", "missing_teeth", "dentition"}
#: form fields (besides ``file``) each kind of job takes
ALLOWED_FIELDS_OF_KIND = {
    "segment": ALLOWED_FIELDS,
    "mesh": {"jaw", "callback_url"},
    "ct": {"jaw", "formats", "callback_url", "threshold_hu"},
    "reconstruction": {"jaw", "formats", "callback_url", "segmentation_job", "landmarks"},
}
#: the collection each kind of job is submitted to (and found at)
COLLECTION_OF_KIND = {
    "segment": "jobs",
    "mesh": "meshes",
    "ct": "ct",
    "reconstruction": "reconstructions",
}
#: the kinds whose ``file`` is a CT volume
VOLUME_KINDS = ("ct", "reconstruction")
#: the result formats each kind of job may be asked for (default: all of them)
FORMATS_OF_KIND = {"reconstruction": RECONSTRUCTION_FORMATS}
#: file parts besides ``file`` each kind of job takes
FILE_PARTS_OF_KIND = {"reconstruction": ("optical",)}
_FIELD_ORDER = (
    "file",
    "optical",
    "segmentation_job",
    "jaw",
    "landmarks",
    "formats",
    "callback_url",
    "missing_teeth",
    "dentition",
    "threshold_hu",
)
_IDEM_RE = re.compile(r"^[\x21-\x7e]{1,255}$")


def upload_limit(settings: ServiceSettings, kind: str) -> int:
    """The body limit of an upload of ``kind`` (bytes): a volume's, plus a scan's for a
    reconstruction (volume and optical scan in one body), else a scan's."""
    if kind == "reconstruction":
        return int(settings.max_volume_upload_bytes) + int(settings.max_upload_bytes)
    if kind == "ct":
        return int(settings.max_volume_upload_bytes)
    return int(settings.max_upload_bytes)


def _queue_full_problem(ctx: ServiceContext, queued: int) -> ProblemError:
    ctx.metrics.uploads.labels("queue_full").inc()
    return ProblemError(
        503,
        f"the queue is full ({queued} jobs waiting, limit "
        f"{ctx.settings.max_queue_depth}); retry later",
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


def _validate_fields(
    ctx: ServiceContext, up: Upload, kind: str = "segment"
) -> tuple[str, list[str], str | None, dict[str, Any]]:
    """jaw, result formats, callback URL and the further job keys of ``kind`` (a CT job's
    ``threshold_hu``) of an upload; 422 problems for unknown or invalid fields."""
    allowed = ALLOWED_FIELDS_OF_KIND[kind]
    parts = FILE_PARTS_OF_KIND.get(kind, ())
    unknown = sorted(set(up.fields) - allowed - set(parts))
    if unknown:
        shown = ", ".join(f for f in _FIELD_ORDER if f == "file" or f in allowed or f in parts)
        raise ProblemError(
            422,
            f"unknown form field(s) {', '.join(map(repr, unknown))}; allowed: {shown}",
            code="validation-error",
        )
    if up.path is None:
        raise ProblemError(
            422,
            "the scan is missing: send it as the multipart part 'file'",
            code="validation-error",
        )
    if up.size == 0:
        code = "volume-format" if kind in VOLUME_KINDS else "mesh-format"
        raise ProblemError(422, "the uploaded file is empty", code=code)
    extra: dict[str, Any] = {}
    jaw: str
    if kind == "ct":
        from toothseg_service.volume_upload import ct_parameters

        params = ct_parameters(up.fields)
        jaw, extra = params.jaw, {"threshold_hu": params.threshold_hu}
    elif kind == "reconstruction":
        from toothseg_service.reconstruction_upload import reconstruction_parameters

        recon = reconstruction_parameters(up.fields)
        jaw = recon.jaw or "auto"
        extra = {"landmarks": recon.landmarks, "segmentation_job": recon.segmentation_job}
    else:
        jaw = _one(up, "jaw", "auto").lower() or "auto"
    if kind not in VOLUME_KINDS and jaw not in JAWS:
        raise ProblemError(
            422, f"jaw must be one of {', '.join(JAWS)}, got {jaw!r}", code="validation-error"
        )
    formats: list[str] = []
    if kind == "mesh":  # a mesh job writes its partition context, no result files
        return jaw, formats, _callback(ctx, up), extra
    known = FORMATS_OF_KIND.get(kind, RESULT_FORMATS)
    for raw in up.fields.get("formats", [",".join(known)]):
        for f in raw.split(","):
            f = f.strip().lower()
            if not f:
                continue
            if f not in known:
                raise ProblemError(
                    422,
                    f"unknown result format {f!r}; use "
                    + ", ".join(known[:-1])
                    + f" and/or {known[-1]}",
                    code="validation-error",
                )
            if f not in formats:
                formats.append(f)
    if not formats:
        formats = list(known)
    return jaw, formats, _callback(ctx, up), extra


def _callback(ctx: ServiceContext, up: Upload) -> str | None:
    callback = _one(up, "callback_url", "") or None
    if callback is not None:
        from toothseg_jobs.callbacks import check_callback_url

        why = check_callback_url(callback, ctx.settings.callback_allowlist)
        if why:
            raise ProblemError(422, why, code="callback-not-allowed")
    return callback


def scan_extension(filename: str | None) -> str:
    """The extension of a scan upload named ``filename``; 415 ``unsupported-format`` unless
    it is a mesh format the library reads."""
    from toothseg.io.mesh_io import SUPPORTED_FORMATS

    name = (filename or "").lower()
    ext = name.rsplit(".", 1)[-1] if "." in name else ""
    if ext not in SUPPORTED_FORMATS:
        shown = f"'.{ext}'" if ext else "(no extension)"
        raise ProblemError(
            415,
            f"unsupported file type {shown} of {filename!r}; send "
            + ", ".join(f.upper() for f in SUPPORTED_FORMATS),
            code="unsupported-format",
        )
    return ext


def inspect_scan(path: str, ext: str, filename: str, max_faces: int) -> dict[str, Any]:
    """Format and triangle count of the upload, in bounded memory (:mod:`toothseg_service.sniff`);
    the worker parses it."""
    from toothseg_service.sniff import inspect_upload

    return inspect_upload(path, ext, filename, max_faces)


async def accept_upload(
    request: Request, ctx: ServiceContext, principal: Principal, kind: str
) -> JSONResponse:
    """Stream, check and queue an uploaded scan (or CT volume) as a job of ``kind``
    (``segment``, ``mesh``, ``ct`` or ``reconstruction``): the whole of ``POST /v1/jobs``,
    ``POST /v1/meshes``, ``POST /v1/ct`` and ``POST /v1/reconstructions`` (limits,
    Idempotency-Key, 202)."""
    settings = ctx.settings
    collection = COLLECTION_OF_KIND[kind]
    idem = request.headers.get("idempotency-key")
    if idem is not None and not _IDEM_RE.match(idem):
        raise ProblemError(
            422, "Idempotency-Key must be 1-255 visible ASCII characters", code="validation-error"
        )
    if idem is None:
        await run_in_threadpool(_queue_full, ctx)
    up = await parse_upload(
        request,
        ctx.storage,
        upload_limit(settings, kind),
        extra_files=FILE_PARTS_OF_KIND.get(kind, ()),
    )
    try:
        ctx.metrics.upload_bytes.inc(up.size + sum(p.size for p in up.parts.values()))
        jaw, formats, callback, extra = _validate_fields(ctx, up, kind)
        missing, dentition = _hints(up) if kind == "segment" else ([], None)
        assert up.path is not None
        if kind in VOLUME_KINDS:
            from toothseg_service.volume_upload import inspect_volume, volume_extension

            ext = volume_extension(up)
            summary = await run_in_threadpool(
                inspect_volume, str(up.path), up.filename or "", settings.max_volume_voxels
            )
        else:
            ext = scan_extension(up.filename)
            summary = await run_in_threadpool(
                inspect_scan, str(up.path), ext, up.filename or f"upload.{ext}", settings.max_faces
            )
        optical = None
        if kind == "reconstruction":
            from toothseg_service.reconstruction_upload import optical_source

            named = extra.pop("segmentation_job")
            optical = await run_in_threadpool(optical_source, ctx, up, named, principal)
            extra["optical"] = optical.summary
        payload: list[Any] = [up.sha256, jaw, formats, callback]
        if missing or dentition:  # (no hints: the same payload hash as before hints existed)
            payload += [missing, dentition]
        if kind != "segment":  # the same key on another collection is another payload
            payload.append(kind)
        if extra:
            payload.append(extra)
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
                        Location=f"{base_url(ctx)}/v1/{collection}/{stored_id}",
                        **{"Idempotent-Replayed": "true"},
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
        if optical is not None:
            from toothseg_service.reconstruction_upload import adopt_optical

            try:
                dest = await run_in_threadpool(adopt_optical, ctx, up, optical, job_id)
            except ProblemError:
                ctx.storage.delete_job_files(job_id)
                if idem is not None:
                    await run_in_threadpool(ctx.store.idempotency_drop, f"{principal.id}:{idem}")
                raise
            extra["optical_file"] = str(dest.relative_to(ctx.storage.root))
        job = new_job(
            job_id=job_id,
            kind=kind,
            principal=principal.id,
            scan_file=str(scan.relative_to(ctx.storage.root)),
            input={"filename": up.filename, "bytes": up.size, "sha256": up.sha256, **summary},
            ttl_s=settings.result_ttl_s,
            jaw=jaw,
            formats=formats,
            missing_teeth=missing,
            dentition=dentition,
            callback_url=callback,
            idempotency_key=idem,
            **extra,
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
                503,
                f"the job queue is unreachable: {type(exc).__name__}",
                code="queue-unavailable",
                headers={"Retry-After": str(settings.retry_after_s)},
            ) from None
        ctx.metrics.uploads.labels("accepted").inc()
        headers["Location"] = f"{base_url(ctx)}/v1/{collection}/{job_id}"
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
    return job_response(public_job(job, base_url(ctx)), 201 if terminal and extra else 202, headers)
