"""/v1/meshes: interactive two-click tooth partition (paper 001).

``POST /v1/meshes`` queues a job of ``kind: mesh`` through the same upload path, store and
workers as ``POST /v1/jobs``.  The worker runs the automatic segmentation (for the FDI
suggestion), :func:`~toothseg.interactive.context.prepare_partition`, and writes the context to
``<data_dir>/jobs/<id>/partition.npz`` on the shared storage.  Clicks are then answered
synchronously by whichever API process receives them: it reads that file (the job record
in the shared store says whether it is ready), keeps the last :data:`CONTEXT_CACHE_SIZE`
contexts in memory with their caches warm, and runs
:func:`~toothseg.interactive.partition.partition_tooth` in the thread pool.
"""

from __future__ import annotations

import copy
import json
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fastapi import APIRouter, Depends, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, JSONResponse

from toothseg_jobs.problems import ProblemError, problem_of_error
from toothseg_jobs.views import public_job
from toothseg_service.auth import Principal
from toothseg_service.context import ServiceContext, get_ctx
from toothseg_service.routes.common import (
    accepted_headers,
    idempotency_parameter,
    problem_responses,
    require_key,
)
from toothseg_service.routes.jobs import (
    _ID_RE,
    _SUBMIT_BODY,
    _base,
    _json,
    accept_upload,
    prefer_parameter,
    wait_for_job,
    waited_headers,
)
from toothseg_service.schemas import (
    _MESH_EXAMPLE,
    Job,
    LabelsRequest,
    LabelsSummary,
    PartitionDoc,
    PartitionRequest,
)

if TYPE_CHECKING:
    from toothseg.errors import ToothSegError
    from toothseg.interactive.context import PartitionContext

router = APIRouter(prefix="/v1", tags=["meshes"])

#: partition contexts kept in memory per API process
CONTEXT_CACHE_SIZE = 8


def _mesh_body() -> dict[str, Any]:
    """The multipart body of POST /v1/jobs without ``formats`` (a mesh has no result files)."""
    body: dict[str, Any] = copy.deepcopy(_SUBMIT_BODY)
    props = body["content"]["multipart/form-data"]["schema"]["properties"]
    props.pop("formats")
    props["jaw"]["description"] = "Jaw for the automatic segmentation that suggests FDI numbers."
    return body


_MESH_BODY = _mesh_body()

_MESH_CONTENT = {"application/json": {"example": _MESH_EXAMPLE}}


# --------------------------------------------------------------------------- the context cache


@dataclass
class CachedContext:
    """A loaded, warmed context and the lock that serialises the clicks on it."""

    ctx: PartitionContext
    lock: threading.Lock


class ContextCache:
    """Per-process LRU of partition contexts, keyed by file path, mtime and size.

    A file that is replaced (new mtime or size) is loaded again; the old entry is dropped.
    Loading one key happens once even when several requests ask for it at the same time.
    """

    def __init__(self, capacity: int = CONTEXT_CACHE_SIZE) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self._items: OrderedDict[tuple[str, int, int], CachedContext] = OrderedDict()
        self._loading: dict[tuple[str, int, int], threading.Lock] = {}
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def __len__(self) -> int:
        return len(self._items)

    def get(self, path: Path) -> tuple[CachedContext, bool]:
        """The context stored at ``path`` and whether it came from memory.

        Raises
        ------
        FileNotFoundError
            No file at ``path``.
        ToothSegError
            The file is not a partition context this version reads.
        """
        st = path.stat()
        key = (str(path), st.st_mtime_ns, st.st_size)
        with self._lock:
            hit = self._items.get(key)
            if hit is not None:
                self._items.move_to_end(key)
                self.hits += 1
                return hit, True
            loading = self._loading.setdefault(key, threading.Lock())
        with loading:
            with self._lock:
                hit = self._items.get(key)
                if hit is not None:
                    self._items.move_to_end(key)
                    self.hits += 1
                    return hit, True
            try:
                entry = CachedContext(_load_context(path), threading.Lock())
            finally:
                with self._lock:
                    self._loading.pop(key, None)
            with self._lock:
                for old in [k for k in self._items if k[0] == key[0]]:
                    del self._items[old]
                self._items[key] = entry
                while len(self._items) > self.capacity:
                    self._items.popitem(last=False)
                self.misses += 1
        return entry, False


def _load_context(path: Path) -> PartitionContext:
    from toothseg.interactive.context import PartitionContext
    from toothseg.interactive.partition import PartitionParams

    ctx = PartitionContext.from_bytes(path.read_bytes())
    p = PartitionParams()
    ctx.warm(p.f_s, p.f_l, p.lam)
    return ctx


def context_cache(request: Request) -> ContextCache:
    """The app's context cache (created on first use)."""
    state = request.app.state
    cache = getattr(state, "partition_contexts", None)
    if cache is None:
        cache = state.partition_contexts = ContextCache()
    return cache  # type: ignore[no-any-return]


# --------------------------------------------------------------------------- lookups


def _mesh_job(ctx: ServiceContext, mesh_id: str, status: int, principal: Principal) -> dict[str, Any]:
    """The mesh job ``mesh_id``; ``status`` (404 or 422) if there is none or it is another tenant's."""
    job = ctx.store.get(mesh_id) if _ID_RE.match(mesh_id) else None
    if job is None or not principal.owns(job):
        raise ProblemError(
            status,
            f"no mesh {mesh_id}: upload the scan with POST /v1/meshes first (meshes expire with their job)",
            code="mesh-not-found",
            mesh_id=mesh_id,
        )
    if job.get("kind", "segment") != "mesh":
        raise ProblemError(
            status,
            f"{mesh_id} is a segmentation job, not a mesh: upload the scan with POST /v1/meshes",
            code="mesh-not-found",
            mesh_id=mesh_id,
        )
    return job


def _ready_mesh(ctx: ServiceContext, mesh_id: str, principal: Principal) -> dict[str, Any]:
    """A mesh whose pre-computation succeeded: 422 unknown, 409 not ready / failed / canceled."""
    job = _mesh_job(ctx, mesh_id, 422, principal)
    state = job["state"]
    if state in ("queued", "running"):
        raise ProblemError(
            409,
            f"the mesh is {state}: its pre-computation is not ready; retry after the Retry-After delay",
            code="mesh-not-ready",
            headers={"Retry-After": str(ctx.settings.retry_after_s)},
            state=state,
            progress=float(job.get("progress") or 0.0),
        )
    if state == "failed":
        err = job.get("error") or {}
        raise ProblemError(
            409,
            f"the mesh's pre-computation failed: {err.get('detail', 'no reason recorded')}",
            code="mesh-failed",
            state=state,
            job_error=err or None,
        )
    if state != "succeeded":
        raise ProblemError(409, f"the mesh is {state}; upload it again", code="mesh-failed", state=state)
    return job


def _context(request: Request, ctx: ServiceContext, mesh_id: str) -> tuple[CachedContext, bool]:
    from toothseg.errors import ToothSegError

    path = ctx.storage.partition_path(mesh_id)
    try:
        return context_cache(request).get(path)
    except FileNotFoundError:
        raise ProblemError(
            422,
            f"the pre-computation of mesh {mesh_id} is gone (deleted or expired); upload the scan again",
            code="mesh-not-found",
            mesh_id=mesh_id,
        ) from None
    except ToothSegError as exc:
        raise ProblemError(
            422,
            f"the pre-computation of mesh {mesh_id} cannot be read by this server ({exc}); upload the scan again",
            code="context-unreadable",
        ) from None


def _library_problem(exc: ToothSegError) -> ProblemError:
    doc = problem_of_error(exc)
    return ProblemError(doc["status"], doc["detail"], code=exc.code, title=doc["title"])


# --------------------------------------------------------------------------- routes


@router.post(
    "/meshes",
    status_code=202,
    response_model=Job,
    operation_id="submitMesh",
    summary="Upload a scan for interactive partition",
    openapi_extra={
        "requestBody": _MESH_BODY,
        "parameters": [idempotency_parameter("mesh", "mesh-2026-05-09-0001"), prefer_parameter("mesh")],
    },
    responses={
        201: {
            "model": Job,
            "description": "With `Prefer: wait=N`: the mesh reached a terminal state within N seconds.",
            "content": _MESH_CONTENT,
            "headers": {"Location": accepted_headers("mesh")["Location"], **waited_headers()},
        },
        202: {
            "description": "Accepted; poll the Location until `succeeded` (or wait with `Prefer: wait=N`), "
            "then send clicks.",
            "content": _MESH_CONTENT,
            "headers": {**accepted_headers("mesh"), **waited_headers()},
        },
        **problem_responses(400, 401, 413, 415, 422, 503),
    },
)
async def submit_mesh(
    request: Request, ctx: ServiceContext = Depends(get_ctx), principal: Principal = Depends(require_key)
) -> JSONResponse:
    """Upload a scan (multipart, optional `jaw` and `callback_url`); a worker pre-computes its
    partition context (and its automatic labels, for the FDI suggestions)."""
    return await accept_upload(request, ctx, principal, "mesh")


@router.get(
    "/meshes/{mesh_id}",
    response_model=Job,
    operation_id="getMesh",
    summary="Mesh state, progress and pre-computation summary",
    openapi_extra={"parameters": [prefer_parameter("mesh")]},
    responses={
        200: {
            "content": _MESH_CONTENT,
            "description": "The mesh job (with `Prefer: wait=N`: once terminal, or after N seconds).",
            "headers": waited_headers(),
        },
        **problem_responses(401, 404, 422),
    },
)
async def get_mesh(
    mesh_id: str, request: Request, ctx: ServiceContext = Depends(get_ctx), principal: Principal = Depends(require_key)
) -> JSONResponse:
    job = await run_in_threadpool(_mesh_job, ctx, mesh_id, 404, principal)
    waited, extra = await wait_for_job(request, ctx, job)
    if waited is None:
        raise ProblemError(404, f"no mesh {mesh_id}", code="mesh-not-found", mesh_id=mesh_id)
    headers = {"Vary": "Prefer", **extra}
    if waited["state"] in ("queued", "running"):
        headers["Retry-After"] = str(ctx.settings.retry_after_s)
    return _json(public_job(waited, _base(ctx)), 200, headers)


@router.post(
    "/meshes/{mesh_id}/partitions",
    response_model=PartitionDoc,
    operation_id="createPartition",
    summary="Cut one tooth off with two clicks",
    responses={
        200: {
            "description": "The tooth: boundary polyline, vertex ids, suggested FDI number. "
            "`X-Context-Cache: hit|miss` tells whether this process had the mesh in memory.",
            "headers": {"X-Context-Cache": {"schema": {"type": "string", "enum": ["hit", "miss"]}}},
        },
        **problem_responses(401, 409, 422),
    },
)
async def create_partition(
    mesh_id: str,
    body: PartitionRequest,
    request: Request,
    ctx: ServiceContext = Depends(get_ctx),
    principal: Principal = Depends(require_key),
) -> JSONResponse:
    """Two clicks at the interproximal gaps either side of one tooth.  422 for an unknown mesh,
    clicks off the mesh, further apart than a tooth or on the same side (`invalid-clicks`), or no
    closed boundary (`partition-failed`); 409 while the mesh is not ready or if it failed."""
    await run_in_threadpool(_ready_mesh, ctx, mesh_id, principal)
    entry, hit = await run_in_threadpool(_context, request, ctx, mesh_id)
    doc = await run_in_threadpool(_partition, entry, body)
    return JSONResponse(doc, headers={"X-Context-Cache": "hit" if hit else "miss"})


def _partition(entry: CachedContext, body: PartitionRequest) -> dict[str, Any]:
    from toothseg.errors import ToothSegError
    from toothseg.interactive.partition import partition_tooth

    points = [list(p) for p in body.points]
    with entry.lock:
        try:
            part = partition_tooth(
                entry.ctx, points, refine_lingual=body.refine_lingual,
                inside=None if body.inside is None else list(body.inside),
                outside=None if body.outside is None else list(body.outside),
            )
        except ToothSegError as exc:
            raise _library_problem(exc) from None
    return part.to_dict()


@router.put(
    "/meshes/{mesh_id}/labels",
    response_model=LabelsSummary,
    operation_id="saveLabels",
    summary="Save a labelling: interactive teeth merged over the automatic labels",
    responses=problem_responses(401, 409, 422),
)
async def put_labels(
    mesh_id: str,
    body: LabelsRequest,
    request: Request,
    ctx: ServiceContext = Depends(get_ctx),
    principal: Principal = Depends(require_key),
) -> JSONResponse:
    """Each given tooth replaces the automatic tooth of its FDI number and whatever else lies
    under it (`keep_automatic`, the default) or is laid over all gum.  422 for overlapping
    teeth, a bad FDI number or vertex id, an unknown mesh."""
    await run_in_threadpool(_ready_mesh, ctx, mesh_id, principal)
    entry, _hit = await run_in_threadpool(_context, request, ctx, mesh_id)
    summary = await run_in_threadpool(_save_labels, ctx, mesh_id, entry, body)
    return JSONResponse(summary)


def _save_labels(ctx: ServiceContext, mesh_id: str, entry: CachedContext, body: LabelsRequest) -> dict[str, Any]:
    import numpy as np

    from toothseg import __version__
    from toothseg.errors import ToothSegError
    from toothseg.interactive.partition import merge_labels
    from toothseg_service.schemas import LOWER_FDI, UPPER_FDI

    pctx = entry.ctx
    n = int(pctx.n_input_vertices)
    wrong = sorted(
        t.fdi for t in body.teeth
        if (pctx.jaw == "lower" and t.fdi in UPPER_FDI) or (pctx.jaw == "upper" and t.fdi in LOWER_FDI)
    )
    if wrong:
        raise ProblemError(
            422,
            f"tooth {', '.join(map(str, wrong))} is not in the {pctx.jaw} jaw, and mesh {mesh_id} is a "
            f"{pctx.jaw} jaw ({'31-38, 41-48' if pctx.jaw == 'lower' else '11-18, 21-28'})",
            code="validation-error",
            jaw=pctx.jaw,
        )
    base = None
    if body.keep_automatic:
        base = pctx.input_auto_labels()  # per input vertex, as the model labelled them
    teeth = [(t.fdi, t.vertices) for t in body.teeth]
    try:
        labels = merge_labels(n, teeth, base=base)
    except ToothSegError as exc:
        raise _library_problem(exc) from None
    codes = np.unique(labels[labels > 0])
    instances = np.where(labels > 0, np.searchsorted(codes, labels) + 1, 0).astype(np.int32)
    given = sorted(int(t.fdi) for t in body.teeth)
    jaws = {"upper" if c < 30 else "lower" for c in codes.tolist()}
    jaw = jaws.pop() if len(jaws) == 1 else pctx.jaw
    counts = np.bincount(labels, minlength=int(codes.max()) + 1 if codes.size else 1)
    doc = {
        "id_patient": "",
        "jaw": jaw,
        "labels": labels.astype(int).tolist(),
        "instances": instances.astype(int).tolist(),
        "teeth": [
            {"fdi": int(c), "vertex_count": int(counts[c]),
             "source": "interactive" if int(c) in given else "automatic"}
            for c in codes
        ],
        "n_vertices": n,
        "keep_automatic": bool(body.keep_automatic),
        "version": __version__,
        "mesh_id": mesh_id,
    }
    data = json.dumps(doc, separators=(",", ":")).encode()
    sha = ctx.storage.write_atomic(ctx.storage.labels_path(mesh_id), data)
    return {
        "n_teeth": int(codes.size),
        "fdi": [int(c) for c in codes],
        "interactive": given,
        "n_vertices": n,
        "sha256": sha,
        "links": {"self": f"{_base(ctx)}/v1/meshes/{mesh_id}/labels"},
    }


@router.get(
    "/meshes/{mesh_id}/labels",
    operation_id="getLabels",
    summary="The saved labelling (Teeth3DS-style JSON)",
    response_class=FileResponse,
    responses={
        200: {
            "description": "`{id_patient, jaw, labels, instances, teeth, ...}`, one label per vertex of the upload.",
            "content": {
                "application/json": {
                    "schema": {"$ref": "#/components/schemas/SavedLabels"},
                    "example": {"id_patient": "", "jaw": "lower", "labels": [0, 0, 44, 44], "instances": [0, 0, 1, 1]},
                }
            },
        },
        **problem_responses(401, 404, 409, 422),
    },
)
def get_labels(
    mesh_id: str, ctx: ServiceContext = Depends(get_ctx), principal: Principal = Depends(require_key)
) -> FileResponse:
    _ready_mesh(ctx, mesh_id, principal)
    path = ctx.storage.labels_path(mesh_id)
    if not path.exists():
        raise ProblemError(
            404, f"no labels saved for mesh {mesh_id} yet: PUT /v1/meshes/{mesh_id}/labels first",
            code="labels-not-found",
        )
    return FileResponse(path, media_type="application/json", filename=f"{mesh_id}.labels.json",
                        headers={"Cache-Control": "private, no-cache"})
