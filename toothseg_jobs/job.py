"""The job record: its fields, its states and the transitions between them.

The stores keep a job as a JSON document (``Job = dict[str, Any]``, the wire and storage
form); :class:`JobRecord` is its schema, and :func:`new_job` builds the document of a
freshly queued job from it (it was a 30-key literal inside the upload route).  Every state
change still goes through :meth:`toothseg_jobs.store.JobStore.update`, a compare-and-set on
the current state; :data:`TRANSITIONS` lists the changes the API, the workers and the
reaper make, and :func:`check_transition` refuses any other.
"""

from __future__ import annotations

import time
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from toothseg_jobs.store.base import STATES, Job

State = Literal["queued", "running", "succeeded", "failed", "canceled"]

#: state -> the states a job may move to from it (and who makes the move)
TRANSITIONS: dict[str, frozenset[str]] = {
    # a worker claims it; DELETE cancels it
    "queued": frozenset({"running", "canceled"}),
    # the runner finishes it; a cancel request stops it at a stage boundary; the reaper
    # requeues (or fails, after max_attempts) the job of a dead worker
    "running": frozenset({"succeeded", "failed", "canceled", "queued"}),
    "succeeded": frozenset(),
    "failed": frozenset(),
    "canceled": frozenset(),
}


def check_transition(old: str, new: str) -> None:
    """Refuse a state change the job lifecycle does not have.

    Raises
    ------
    ValueError
        ``old`` or ``new`` is not a state, or ``new`` cannot follow ``old``.
    """
    if old not in TRANSITIONS or new not in TRANSITIONS:
        raise ValueError(f"unknown job state: {old!r} -> {new!r} (states: {', '.join(STATES)})")
    if new not in TRANSITIONS[old]:
        raise ValueError(f"a {old} job cannot become {new}")


class JobInput(BaseModel):
    """What the upload held (from the bounded-memory sniff of the file): a scan's vertex and
    triangle counts, or a CT volume's grid (``shape``, ``n_voxels``; no vertices or faces).
    """

    filename: str | None
    format: str
    bytes: int = Field(ge=0)
    sha256: str
    n_vertices: int | None = Field(default=None, ge=0)
    n_faces: int | None = Field(default=None, ge=0)
    shape: list[int] | None = None
    n_voxels: int | None = Field(default=None, ge=0)


class JobRecord(BaseModel):
    """The stored job document.  Workers add their own keys as the job runs (``result``,
    ``repairs``, ``timings_ms``, ``error``, ``requeued_reason``, ...); unknown keys are kept.
    """

    model_config = ConfigDict(extra="allow")

    id: str
    kind: Literal["segment", "mesh", "ct", "reconstruction"] | str = "segment"
    state: State = "queued"
    stage: str | None = None
    progress: float = Field(default=0.0, ge=0.0, le=1.0)
    cancel_requested: bool = False
    created_at: float
    updated_at: float
    started_at: float | None = None
    finished_at: float | None = None
    expires_at: float | None = None
    ttl_s: float = Field(gt=0)
    jaw: str = "auto"
    formats: list[str] = Field(default_factory=list)
    #: numbering hints of a segment job (issue 12): FDI numbers known absent, "permanent" / "mixed"
    missing_teeth: list[int] = Field(default_factory=list)
    dentition: str | None = None
    #: tooth threshold override of a CT job (HU; None: from the volume's histogram)
    threshold_hu: float | None = None
    attempts: int = Field(default=0, ge=0)
    owner: str | None = None
    principal: str
    idempotency_key: str | None = None
    scan_file: str
    input: JobInput
    callback_url: str | None = None
    callback: dict[str, Any] | None = None
    result: dict[str, Any] | None = None
    repairs: list[Any] = Field(default_factory=list)
    timings_ms: dict[str, float] = Field(default_factory=dict)
    error: dict[str, Any] | None = None


def new_job(
    *,
    job_id: str,
    kind: str,
    principal: str,
    scan_file: str,
    input: dict[str, Any],
    ttl_s: float,
    jaw: str = "auto",
    formats: list[str] | None = None,
    callback_url: str | None = None,
    idempotency_key: str | None = None,
    now: float | None = None,
    **extra: Any,
) -> Job:
    """The document of a job just queued (validated by :class:`JobRecord`).

    Parameters
    ----------
    job_id, kind, principal, scan_file : str
        ``kind`` is ``"segment"``, ``"mesh"``, ``"ct"`` or ``"reconstruction"`` (whose extra
        keys are ``optical_file``, ``optical`` and ``landmarks``); ``scan_file`` is relative
        to the storage root.
    input : dict
        :class:`JobInput` fields.
    ttl_s : float
        Seconds a finished job is kept.
    extra
        Further keys of the job kind (kept as given).

    Returns
    -------
    dict
        JSON-ready; the stores keep it as it is.
    """
    t = time.time() if now is None else float(now)
    record = JobRecord(
        id=job_id,
        kind=kind,
        created_at=t,
        updated_at=t,
        ttl_s=ttl_s,
        jaw=jaw,
        formats=list(formats or []),
        principal=principal,
        idempotency_key=idempotency_key,
        scan_file=scan_file,
        input=JobInput(**input),
        callback_url=callback_url,
        callback=None
        if callback_url is None
        else {"url": callback_url, "state": "pending", "attempts": 0},
        **extra,
    )
    doc = record.model_dump(mode="json")
    for key in ("shape", "n_voxels"):  # a volume's grid: absent from a scan's input
        if doc["input"].get(key) is None:
            doc["input"].pop(key, None)
    return doc
