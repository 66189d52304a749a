"""What the API checks of a reconstruction upload (``POST /v1/reconstructions``) before
queueing it, besides the volume's own checks (:mod:`toothseg_service.volume_upload`).

The optical scan is either the multipart file part ``optical`` (checked as a ``POST
/v1/jobs`` scan: its extension, its content against it, its triangle count against
``max_faces``, in bounded memory) or ``segmentation_job``, the id of a succeeded
segmentation job of the same API key: its GLB result holds the scan in the upload's frame,
vertex order and faces, and is copied into the new job's folder (the segmentation job may
expire first).  Another key's job answers 404 exactly as an unknown id does.  ``landmarks``
is the JSON of ``toothseg reconstruct --landmarks`` (:func:`toothseg.ct.complete.parse_landmarks`).
Exactly one of ``optical`` and ``segmentation_job`` must be given (422 otherwise).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from toothseg_jobs.problems import ProblemError
from toothseg_service.auth import Principal
from toothseg_service.context import ServiceContext
from toothseg_service.recon_schemas import ReconstructionParams
from toothseg_service.upload import Upload
from toothseg_service.volume_upload import form_problem

#: the file part of the optical scan
OPTICAL_PART = "optical"


@dataclass
class OpticalSource:
    """Where a reconstruction's optical scan comes from and its public summary."""

    summary: dict[str, Any]
    ext: str
    #: the segmentation job's GLB result to copy (None: the ``optical`` upload part)
    copy_from: Path | None = None


def reconstruction_parameters(fields: dict[str, list[str]]) -> ReconstructionParams:
    """The reconstruction form fields (``jaw``, ``segmentation_job``, ``landmarks``), validated.

    Raises
    ------
    ProblemError
        422 ``validation-error``: a field given twice, an invalid jaw, landmarks that are not
        JSON or not at least 3 CT/optical pairs of finite 3-D points, or ``optical`` sent as
        a plain form field instead of a file part.
    """
    from toothseg.ct.complete import parse_landmarks
    from toothseg.errors import ToothSegError

    if OPTICAL_PART in fields:
        raise ProblemError(
            422,
            "send the optical scan as a file part 'optical' (with a file name), not as a "
            "form field",
            code="validation-error",
        )
    raw: dict[str, Any] = {}
    for name in ("jaw", "segmentation_job", "landmarks"):
        vals = [v.strip() for v in fields.get(name, [])]
        if len(vals) > 1:
            raise ProblemError(
                422, f"field {name!r} given {len(vals)} times", code="validation-error"
            )
        if vals and vals[0]:
            raw[name] = vals[0].lower() if name == "jaw" else vals[0]
    if "landmarks" in raw:
        try:
            ct, optical = parse_landmarks(json.loads(raw["landmarks"]), "landmarks")
        except (ValueError, RecursionError) as exc:  # JSONDecodeError, ToothSegError, nesting
            detail = (
                str(exc)
                if isinstance(exc, ToothSegError)
                else f"landmarks: not JSON ({type(exc).__name__}: {exc})"
            )
            raise ProblemError(
                422,
                detail,
                code="validation-error",
                errors=[{"loc": ["body", "landmarks"], "msg": detail, "type": "value_error"}],
            ) from None
        raw["landmarks"] = [
            {"ct": [float(x) for x in a], "optical": [float(x) for x in b]}
            for a, b in zip(ct, optical, strict=True)
        ]
    try:
        return ReconstructionParams.model_validate(raw)
    except ValidationError as exc:
        raise form_problem(exc, 1) from None


def optical_source(
    ctx: ServiceContext, up: Upload, segmentation_job: str | None, principal: Principal
) -> OpticalSource:
    """Check the optical scan of a reconstruction upload: the ``optical`` part or the
    ``segmentation_job``, exactly one of them.

    Raises
    ------
    ProblemError
        422 ``validation-error`` (both or neither given), 413 (an optical part over
        ``max_upload_bytes``), the scan checks of ``POST /v1/jobs`` (415, 422
        ``mesh-format``, ``mesh-too-large``), 404 ``job-not-found`` (no segmentation job of
        this key with that id), 409 ``job-not-finished`` / ``job-has-no-result`` (it has not
        succeeded) or ``format-not-requested`` (it has no GLB result).
    """
    part = up.parts.get(OPTICAL_PART)
    named = segmentation_job
    if (part is None) == (named is None):
        raise ProblemError(
            422,
            "give exactly one optical scan: the file part 'optical' or the field "
            "'segmentation_job' (the id of a succeeded segmentation job)"
            + ("; both were sent" if part is not None else "; neither was sent"),
            code="validation-error",
        )
    if part is not None:
        return _uploaded_optical(ctx, part.filename, part.path, part.size, part.sha256)
    assert named is not None
    return _segmentation_optical(ctx, named, principal)


def _uploaded_optical(
    ctx: ServiceContext, filename: str | None, path: Path | None, size: int, sha256: str
) -> OpticalSource:
    from toothseg_service.admission import inspect_scan, scan_extension

    limit = ctx.settings.max_upload_bytes
    if size > limit:
        raise ProblemError(
            413,
            f"the optical scan exceeds the server's limit of {limit} bytes",
            code="payload-too-large",
            max_upload_bytes=limit,
        )
    if size == 0 or path is None:
        raise ProblemError(422, "the optical scan is empty", code="mesh-format")
    ext = scan_extension(filename)
    summary = inspect_scan(str(path), ext, filename or f"optical.{ext}", ctx.settings.max_faces)
    return OpticalSource(
        {
            "filename": filename,
            "bytes": size,
            "sha256": sha256,
            **summary,
            "segmentation_job": None,
        },
        ext,
    )


def _segmentation_optical(ctx: ServiceContext, job_id: str, principal: Principal) -> OpticalSource:
    from toothseg_service.job_access import owned_job

    try:
        seg = owned_job(ctx, job_id, principal, "segment")
    except ProblemError:  # unknown, another key's, or not a segmentation: all the same 404
        raise ProblemError(
            404, f"segmentation_job: no segmentation job {job_id}", code="job-not-found"
        ) from None
    state = seg["state"]
    if state != "succeeded":
        running = state in ("queued", "running")
        raise ProblemError(
            409,
            f"segmentation_job {job_id} is {state}; "
            + ("wait until it has succeeded" if running else "it has no scan to reconstruct"),
            code="job-not-finished" if running else "job-has-no-result",
            state=state,
            headers={"Retry-After": str(ctx.settings.retry_after_s)} if running else None,
        )
    files = (seg.get("result") or {}).get("files", {})
    path = ctx.storage.result_path(job_id, "glb")
    if "glb" not in files or not path.exists():
        raise ProblemError(
            409,
            f"segmentation_job {job_id} has no GLB result (submitted without formats=glb, "
            "or expired), which holds its scan; upload the scan as 'optical' instead",
            code="format-not-requested",
        )
    inp = seg.get("input") or {}
    return OpticalSource(
        {
            "filename": inp.get("filename"),
            "format": "glb",
            "bytes": int(files["glb"]["bytes"]),
            "sha256": str(files["glb"]["sha256"]),
            "n_vertices": inp.get("n_vertices"),
            "n_faces": inp.get("n_faces"),
            "segmentation_job": job_id,
        },
        "glb",
        copy_from=path,
    )


def adopt_optical(ctx: ServiceContext, up: Upload, source: OpticalSource, job_id: str) -> Path:
    """Put the optical scan into the job's folder (move the upload part, or copy the
    segmentation job's GLB); returns its path.

    Raises
    ------
    ProblemError
        409 ``result-gone``: the segmentation job's GLB was deleted meanwhile.
    """
    dest = ctx.storage.optical_path(job_id, source.ext)
    if source.copy_from is None:
        part = up.parts[OPTICAL_PART]
        assert part.path is not None
        ctx.storage.adopt_upload(part.path, job_id, source.ext, dest)
        part.path = None
        return dest
    dest.parent.mkdir(parents=True, exist_ok=True)
    try:
        shutil.copyfile(source.copy_from, dest)
    except FileNotFoundError:
        raise ProblemError(
            409,
            f"the GLB result of segmentation_job {source.summary['segmentation_job']} is gone "
            "(deleted or expired)",
            code="result-gone",
        ) from None
    return dest
