"""What the API checks of a CT volume upload (``POST /v1/ct``) before queueing it.

The form fields are validated by :class:`~toothseg_service.ct_schemas.CTParams` (pydantic:
an invalid one is 422 ``validation-error`` with ``errors``).  The file is never read whole
here: :func:`toothseg.io.volume_header.peek_volume` names its format from the extension,
checks the content against it and reads the grid size from the header (NIfTI, NRRD, the
first DICOM slice of a zip and its member count; a zip's member paths and compression
ratios from its directory), so a volume over ``max_volume_voxels``, a zip bomb or a member
escaping the folder is refused before a worker unpacks anything.  The worker reads the
volume with :func:`toothseg.io.volume.load_volume`; what only a full read finds (missing
slices, mixed series, no teeth) fails the job with the same problem document.
"""

from __future__ import annotations

from typing import Any

from pydantic import ValidationError

from toothseg_jobs.problems import ProblemError, problem_of_error
from toothseg_service.ct_schemas import CTParams
from toothseg_service.upload import Upload


def ct_parameters(fields: dict[str, list[str]]) -> CTParams:
    """The CT form fields (``jaw``, ``threshold_hu``) of an upload, validated.

    Raises
    ------
    ProblemError
        422 ``validation-error`` naming each invalid field (``errors``: loc, msg, type).
    """
    raw: dict[str, Any] = {}
    for name in ("jaw", "threshold_hu"):
        vals = [v.strip() for v in fields.get(name, [])]
        if len(vals) > 1:
            raise ProblemError(
                422, f"field {name!r} given {len(vals)} times", code="validation-error"
            )
        if vals and vals[0]:
            raw[name] = vals[0].lower() if name == "jaw" else vals[0]
    try:
        return CTParams.model_validate(raw)
    except ValidationError as exc:
        raise form_problem(exc, -1) from None


def form_problem(exc: ValidationError, name_at: int) -> ProblemError:
    """422 ``validation-error`` for a form's fields that failed their pydantic model.

    ``errors`` lists each failure (``loc`` from ``body``, ``msg``, ``type``); the detail
    names each by ``loc[name_at]`` (``-1``: the innermost key, ``1``: the form field).
    """
    errors = [
        {
            "loc": ["body", *(str(p) for p in e.get("loc", ()))],
            "msg": str(e.get("msg", "")),
            "type": str(e.get("type", "")),
        }
        for e in exc.errors()
    ]
    detail = "; ".join(f"{e['loc'][name_at]}: {e['msg']}" for e in errors)
    return ProblemError(422, detail, code="validation-error", errors=errors)


def volume_extension(up: Upload) -> str:
    """The stored extension of a volume upload (``nii``, ``nii.gz``, ``nrrd``, ``zip``); 415
    ``unsupported-format`` for any other file name."""
    from toothseg.errors import ToothSegError
    from toothseg.io.volume_header import volume_extension as ext_of

    try:
        return ext_of(up.filename or "")[0]
    except ToothSegError as exc:
        raise ProblemError(**_status_and_doc(exc)) from None


def inspect_volume(path: str, filename: str, max_voxels: int) -> dict[str, Any]:
    """The input summary of a volume upload from its header: ``{format, shape, n_voxels,
    n_vertices: None, n_faces: None}``.

    Raises
    ------
    ProblemError
        The :class:`~toothseg.errors.ToothSegError`'s own status and code: 415
        ``unsupported-format``; 422 ``volume-format`` (content not of its extension's format,
        malformed or truncated header, data in another file), ``unsafe-archive`` (zip bomb,
        a member path escaping the folder), ``volume-not-3d``, ``volume-too-large``.
    """
    from toothseg.errors import ToothSegError
    from toothseg.io.volume_header import peek_volume

    try:
        header = peek_volume(path, filename, max_voxels=max_voxels)
    except ToothSegError as exc:
        raise ProblemError(**_status_and_doc(exc)) from None
    return {
        "format": header.format,
        "shape": list(header.shape),
        "n_voxels": header.n_voxels,
        "n_vertices": None,
        "n_faces": None,
    }


def _status_and_doc(exc: Exception) -> dict[str, Any]:
    """ProblemError arguments of a library input error (its ``http_status`` and ``code``)."""
    from toothseg.errors import ToothSegError

    assert isinstance(exc, ToothSegError)
    doc = problem_of_error(exc)
    return {
        "status": doc["status"],
        "detail": doc["detail"],
        "code": exc.code,
        "title": doc["title"],
    }
