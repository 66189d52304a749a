"""Python client of the ToothSeg HTTP service (sync :class:`Client`, async :class:`AsyncClient`).

>>> from toothseg.client import Client
>>> with Client("http://127.0.0.1:8000", api_key=None) as ts:         # doctest: +SKIP
...     seg = ts.segment("examples/lower_jaw.ply", jaw="lower")
>>> seg.labels, seg.face_labels, seg.jaw                                 # doctest: +SKIP

``segment`` uploads the scan with ``Prefer: wait`` (one round trip for a job of a few
seconds), waits for the job, downloads the Teeth3DS JSON and returns the same
:class:`toothseg.segmentation.Segmentation` as the in-process :func:`toothseg.segment`
(its ``mesh`` is the local file, parsed once).

Retries: a ``503`` (queue full, too many connections) is retried after its ``Retry-After``
and a connection error after an exponential backoff, ``retries`` times.  Every upload
carries an ``Idempotency-Key`` (a fresh UUID per call unless one is given), so a retried
upload whose first attempt did reach the server returns the same job instead of a second
one.  Errors raise :class:`ServiceError` (or a subclass) carrying the server's RFC 9457
problem document.

Needs ``httpx`` (``pip install 'toothseg[client]'``); it is imported when a client is
created, so ``import toothseg`` does not need it.
"""

from __future__ import annotations

import asyncio
import time
import uuid
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, overload

if TYPE_CHECKING:
    import httpx

    from toothseg.segmentation import Segmentation

#: job states after which nothing changes
TERMINAL_STATES = ("succeeded", "failed", "canceled")
#: the longest ``Prefer: wait`` the service honours (seconds)
MAX_WAIT_S = 60
#: HTTP statuses retried after their ``Retry-After`` (or the backoff)
RETRY_STATUSES = (503,)

PathLike = str | Path


# --------------------------------------------------------------------------- errors


class ServiceError(Exception):
    """An error answer of the service (or no answer at all).

    Attributes
    ----------
    status : int
        HTTP status, 0 when the server could not be reached.
    problem : dict
        The RFC 9457 problem document (``type``, ``title``, ``status``, ``detail``, ...);
        for a failed job, the job's ``error``.
    """

    def __init__(
        self, message: str, status: int = 0, problem: Mapping[str, Any] | None = None
    ) -> None:
        super().__init__(message)
        self.status = int(status)
        self.problem: dict[str, Any] = dict(problem or {})

    @property
    def code(self) -> str:
        """The problem's code: the last part of its ``type`` (``mesh-format``, ``queue-full``, ...)."""
        return str(self.problem.get("type", "")).rsplit("/", 1)[-1]

    @property
    def detail(self) -> str:
        return str(self.problem.get("detail", ""))

    @classmethod
    def from_response(cls, response: httpx.Response) -> ServiceError:
        try:
            doc = response.json()
        except ValueError:
            doc = None
        if not isinstance(doc, dict) or "status" not in doc:
            doc = {
                "type": "about:blank",
                "title": response.reason_phrase,
                "status": response.status_code,
                "detail": response.text[:500],
            }
        kind = ServiceUnavailableError if response.status_code == 503 else cls
        return kind(_describe(doc), response.status_code, doc)


class ServiceUnavailableError(ServiceError):
    """The server stayed unreachable, or kept answering 503, through every retry."""


class JobFailedError(ServiceError):
    """The job ended ``failed`` (``problem`` is its ``error``) or ``canceled``.

    Attributes
    ----------
    job : Job
    """

    def __init__(self, job: Job) -> None:
        doc = job.error or {
            "type": "https://toothseg.dev/problems/job-canceled",
            "title": "Job canceled",
            "status": 409,
            "detail": f"job {job.id} was canceled",
        }
        super().__init__(
            f"job {job.id} {job.state}: {_describe(doc)}", int(doc.get("status") or 0), doc
        )
        self.job = job


class JobTimeoutError(ServiceError, TimeoutError):
    """The job was still queued or running when the client's ``timeout`` ran out.

    Attributes
    ----------
    job : Job
        Its last state.
    """

    def __init__(self, job: Job, timeout_s: float) -> None:
        super().__init__(f"job {job.id} still {job.state} after {timeout_s:g} s")
        self.job = job


def _describe(doc: Mapping[str, Any]) -> str:
    return f"{doc.get('title', 'error')} ({doc.get('status', '?')}): {doc.get('detail', '')}"


# --------------------------------------------------------------------------- documents


@dataclass(frozen=True)
class Job:
    """A job resource of the service (``GET /v1/jobs/{id}``).

    Attributes
    ----------
    id, kind, state : str
        ``kind`` is ``segment``, ``mesh`` or ``ct``; ``state`` one of queued, running, succeeded,
        failed, canceled.
    stage : str or None
        Pipeline stage while running.
    progress : float
        0..1.
    error : dict or None
        The problem document of a failed job.
    result : dict or None
        The result summary of a succeeded job.
    raw : dict
        The whole document.
    """

    id: str
    kind: str
    state: str
    stage: str | None
    progress: float
    error: dict[str, Any] | None
    result: dict[str, Any] | None
    raw: dict[str, Any] = field(repr=False)

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any]) -> Job:
        return cls(
            id=str(doc["id"]),
            kind=str(doc.get("kind", "segment")),
            state=str(doc["state"]),
            stage=doc.get("stage"),
            progress=float(doc.get("progress") or 0.0),
            error=doc.get("error"),
            result=doc.get("result"),
            raw=dict(doc),
        )

    @property
    def terminal(self) -> bool:
        return self.state in TERMINAL_STATES


def segmentation_from_document(doc: Mapping[str, Any], mesh: Any) -> Segmentation:
    """Build a :class:`~toothseg.segmentation.Segmentation` from the service's JSON result.

    Parameters
    ----------
    doc : mapping
        The Teeth3DS document of ``GET /v1/jobs/{id}/result?format=json``.
    mesh : toothseg.types.Mesh
        The scan that was uploaded (its vertices are what ``labels`` number).

    Raises
    ------
    ServiceError
        The document does not label this mesh (wrong number of vertices or faces).
    """
    import numpy as np

    from toothseg.segmentation import Segmentation

    labels = np.asarray(doc["labels"], dtype=np.int32)
    instances = np.asarray(doc["instances"], dtype=np.int32)
    face_labels = np.asarray(doc.get("face_labels", []), dtype=np.int32)
    if labels.shape[0] != mesh.n_vertices or face_labels.shape[0] != mesh.n_faces:
        raise ServiceError(
            f"the result labels {labels.shape[0]} vertices and {face_labels.shape[0]} faces; the local "
            f"scan has {mesh.n_vertices} and {mesh.n_faces}"
        )
    return Segmentation(
        mesh=mesh,
        jaw=str(doc["jaw"]),
        labels=labels,
        instances=instances,
        face_labels=face_labels,
        repairs=list(doc.get("repairs") or []),
        timings_ms=dict(doc.get("timings_ms") or {}),
        model=dict(doc.get("model") or {}),
        version=str(doc.get("version", "")),
        parameterization=dict(doc.get("parameterization") or {}),
        scale=dict(doc.get("scale") or {}),
        fdi_confidence={
            int(t["fdi"]): float(t["fdi_confidence"])
            for t in doc.get("teeth") or []
            if t.get("fdi_confidence") is not None
        },
        fdi_runner_up={
            int(t["fdi"]): int(t.get("fdi_runner_up") or 0) for t in doc.get("teeth") or []
        },
        numbering_confidence=(
            float("nan")
            if doc.get("numbering_confidence") is None
            else float(doc["numbering_confidence"])
        ),
        numbering=dict(doc.get("numbering") or {}),
        warnings=list(doc.get("warnings") or []),
    )


# --------------------------------------------------------------------------- shared plumbing


def _httpx() -> Any:
    try:
        import httpx
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise ImportError("toothseg.client needs httpx: pip install 'toothseg[client]'") from exc
    return httpx


def _retryable_exceptions() -> tuple[type[BaseException], ...]:
    httpx = _httpx()
    return (httpx.TransportError,)


def _retry_delay(
    response: httpx.Response | None, attempt: int, backoff_s: float, max_delay_s: float
) -> float:
    """Seconds before retry number ``attempt`` (0-based): the answer's ``Retry-After`` when it
    has one (delta-seconds), else ``backoff_s * 2**attempt``; at most ``max_delay_s``.
    """
    if response is not None:
        value = response.headers.get("retry-after", "").strip()
        if value.isdigit():
            return min(float(value), max_delay_s)
    return float(min(backoff_s * (2**attempt), max_delay_s))


def _scan_bytes(scan: PathLike | bytes, filename: str | None) -> tuple[bytes, str]:
    if isinstance(scan, bytes | bytearray | memoryview):
        if not filename:
            raise ValueError(
                "filename is required when the scan is given as bytes (its extension names the format)"
            )
        return bytes(scan), filename
    path = Path(scan)
    return path.read_bytes(), filename or path.name


def _form(jaw: str, formats: Iterable[str] | str, callback_url: str | None) -> dict[str, str]:
    fmt = formats if isinstance(formats, str) else ",".join(formats)
    data = {"jaw": jaw, "formats": fmt}
    if callback_url:
        data["callback_url"] = callback_url
    return data


def _wait_header(wait_s: float) -> dict[str, str]:
    n = int(max(0, min(MAX_WAIT_S, round(wait_s))))
    return {"Prefer": f"wait={n}"} if n > 0 else {}


def _load_mesh(data: bytes, filename: str) -> Any:
    from toothseg.io.mesh_io import load_mesh

    ext = filename.rsplit(".", 1)[-1].lower() if "." in filename else None
    return load_mesh(data, file_type=ext)


class _Base:
    def __init__(
        self,
        url: str,
        api_key: str | None = None,
        *,
        timeout_s: float = 30.0,
        retries: int = 4,
        backoff_s: float = 0.5,
        max_retry_delay_s: float = 30.0,
    ) -> None:
        if retries < 0:
            raise ValueError(f"retries must be >= 0, got {retries}")
        self.url = url.rstrip("/")
        self.timeout_s = float(timeout_s)
        self.retries = int(retries)
        self.backoff_s = float(backoff_s)
        self.max_retry_delay_s = float(max_retry_delay_s)
        self.headers = {"Accept": "application/json, application/problem+json"}
        if api_key:
            self.headers["Authorization"] = f"Bearer {api_key}"

    def _timeout(self, wait_s: float) -> Any:
        # a request that waits (Prefer: wait=N) must not time out while the server waits
        return _httpx().Timeout(self.timeout_s + (min(wait_s, MAX_WAIT_S) if wait_s > 0 else 0.0))

    def _check(self, response: httpx.Response, ok: tuple[int, ...]) -> httpx.Response:
        if response.status_code not in ok:
            raise ServiceError.from_response(response)
        return response


# --------------------------------------------------------------------------- sync


class Client(_Base):
    """Blocking client of one ToothSeg service.

    Parameters
    ----------
    url : str
        Base URL, e.g. ``http://127.0.0.1:8000``.
    api_key : str, optional
        Sent as ``Authorization: Bearer <api_key>``.
    timeout_s : float
        Per-request timeout (connect, read, write), not counting a ``Prefer: wait``.
    retries : int
        Retries after a 503 or a connection error (each request; 0 = none).
    backoff_s : float
        First delay of the exponential backoff (when no ``Retry-After`` is given).
    max_retry_delay_s : float
        Longest delay between two attempts.
    transport : httpx.BaseTransport, optional
        Passed to :class:`httpx.Client` (a proxy, a Unix socket, ...).
    """

    def __init__(
        self, url: str, api_key: str | None = None, *, transport: Any = None, **kwargs: Any
    ) -> None:
        super().__init__(url, api_key, **kwargs)
        httpx = _httpx()
        self._http = httpx.Client(
            base_url=self.url, headers=self.headers, transport=transport, timeout=self.timeout_s
        )

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # --- transport --------------------------------------------------------------------------
    def _request(
        self,
        method: str,
        path: str,
        *,
        wait_s: float = 0.0,
        ok: tuple[int, ...] = (200,),
        **kwargs: Any,
    ) -> httpx.Response:
        retryable = _retryable_exceptions()
        attempt = 0
        while True:
            try:
                response = self._http.request(method, path, timeout=self._timeout(wait_s), **kwargs)
            except retryable as exc:
                if attempt >= self.retries:
                    raise ServiceUnavailableError(
                        f"{method} {self.url}{path}: {type(exc).__name__}: {exc} (after {attempt + 1} attempts)"
                    ) from exc
                time.sleep(_retry_delay(None, attempt, self.backoff_s, self.max_retry_delay_s))
                attempt += 1
                continue
            if response.status_code in RETRY_STATUSES and attempt < self.retries:
                time.sleep(_retry_delay(response, attempt, self.backoff_s, self.max_retry_delay_s))
                attempt += 1
                continue
            return self._check(response, ok)

    # --- the API ----------------------------------------------------------------------------
    def submit(
        self,
        scan: PathLike | bytes,
        *,
        jaw: str = "auto",
        formats: Iterable[str] | str = ("json", "glb"),
        filename: str | None = None,
        callback_url: str | None = None,
        idempotency_key: str | None = None,
        wait_s: float = 0.0,
    ) -> Job:
        """``POST /v1/jobs``: upload a scan; with ``wait_s`` > 0 (``Prefer: wait``) the answer
        comes once the job is terminal or after ``wait_s`` (at most 60) seconds.
        """
        data, name = _scan_bytes(scan, filename)
        headers = {"Idempotency-Key": idempotency_key or str(uuid.uuid4()), **_wait_header(wait_s)}
        r = self._request(
            "POST",
            "/v1/jobs",
            wait_s=wait_s,
            ok=(201, 202),
            headers=headers,
            files={"file": (name, data, "application/octet-stream")},
            data=_form(jaw, formats, callback_url),
        )
        return Job.from_dict(r.json())

    def job(self, job_id: str, *, wait_s: float = 0.0) -> Job:
        """``GET /v1/jobs/{id}``; with ``wait_s`` > 0 it answers once the job is terminal or
        after ``wait_s`` (at most 60) seconds.
        """
        r = self._request("GET", f"/v1/jobs/{job_id}", wait_s=wait_s, headers=_wait_header(wait_s))
        return Job.from_dict(r.json())

    def wait(self, job_id: str, *, timeout_s: float = 600.0, job: Job | None = None) -> Job:
        """Wait (``Prefer: wait``, no polling loop) until the job is terminal.

        Raises
        ------
        JobTimeoutError
            Still queued or running after ``timeout_s``.
        """
        deadline = time.monotonic() + timeout_s
        current = job or self.job(job_id)
        while not current.terminal:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise JobTimeoutError(current, timeout_s)
            current = self.job(job_id, wait_s=max(1.0, min(MAX_WAIT_S, remaining)))
        return current

    def result(self, job_id: str) -> dict[str, Any]:
        """``GET /v1/jobs/{id}/result?format=json``: the Teeth3DS document."""
        r = self._request("GET", f"/v1/jobs/{job_id}/result", params={"format": "json"})
        doc: dict[str, Any] = r.json()
        return doc

    def result_glb(self, job_id: str) -> bytes:
        """``GET /v1/jobs/{id}/result?format=glb``: the coloured mesh (binary glTF)."""
        return self._request("GET", f"/v1/jobs/{job_id}/result", params={"format": "glb"}).content

    def cancel(self, job_id: str) -> Job | None:
        """``DELETE /v1/jobs/{id}``: cancel a queued or running job (its new state), or delete a
        finished one (None).
        """
        r = self._request("DELETE", f"/v1/jobs/{job_id}", ok=(200, 202, 204))
        return None if r.status_code == 204 else Job.from_dict(r.json())

    def jobs(
        self, *, limit: int = 20, state: str | None = None, cursor: str | None = None
    ) -> tuple[list[Job], str | None]:
        """``GET /v1/jobs``: one page, newest first, and the next page's cursor."""
        params: dict[str, Any] = {"limit": limit}
        if state:
            params["state"] = state
        if cursor:
            params["cursor"] = cursor
        doc = self._request("GET", "/v1/jobs", params=params).json()
        return [Job.from_dict(j) for j in doc["items"]], doc.get("next_cursor")

    @overload
    def segment(
        self,
        scan: PathLike | bytes,
        *,
        jaw: str = ...,
        wait: Literal[True] = ...,
        filename: str | None = ...,
        timeout_s: float = ...,
        idempotency_key: str | None = ...,
    ) -> Segmentation: ...

    @overload
    def segment(
        self,
        scan: PathLike | bytes,
        *,
        jaw: str = ...,
        wait: Literal[False],
        filename: str | None = ...,
        timeout_s: float = ...,
        idempotency_key: str | None = ...,
    ) -> Job: ...

    def segment(
        self,
        scan: PathLike | bytes,
        *,
        jaw: str = "auto",
        wait: bool = True,
        filename: str | None = None,
        timeout_s: float = 600.0,
        idempotency_key: str | None = None,
    ) -> Segmentation | Job:
        """Segment a scan on the service: the same :class:`~toothseg.segmentation.Segmentation`
        as :func:`toothseg.segment` (``wait=False``: the submitted :class:`Job` at once).

        Parameters
        ----------
        scan : str, Path or bytes
            The scan file (or its bytes, with ``filename`` naming its format).
        jaw : {"auto", "upper", "lower"}
        wait : bool
            Wait for the result (one round trip for a short job, ``Prefer: wait``).
        timeout_s : float
            How long to wait for the job in all.

        Raises
        ------
        ServiceError
            The service refused the upload (``problem`` says why: ``mesh-format``, ...).
        JobFailedError
            The job failed (``problem`` is its error) or was canceled.
        JobTimeoutError
            Not finished within ``timeout_s``.
        """
        data, name = _scan_bytes(scan, filename)
        deadline = time.monotonic() + timeout_s
        job = self.submit(
            data,
            jaw=jaw,
            formats=("json",),
            filename=name,
            idempotency_key=idempotency_key,
            wait_s=min(MAX_WAIT_S, timeout_s) if wait else 0.0,
        )
        if not wait:
            return job
        job = self.wait(job.id, timeout_s=max(0.0, deadline - time.monotonic()), job=job)
        if job.state != "succeeded":
            raise JobFailedError(job)
        return segmentation_from_document(self.result(job.id), _load_mesh(data, name))


# --------------------------------------------------------------------------- async


class AsyncClient(_Base):
    """The :class:`Client` API as coroutines (``async with AsyncClient(url) as ts: await ts.segment(...)``).

    Parameters are those of :class:`Client` (``transport``: an :class:`httpx.AsyncBaseTransport`).
    """

    def __init__(
        self, url: str, api_key: str | None = None, *, transport: Any = None, **kwargs: Any
    ) -> None:
        super().__init__(url, api_key, **kwargs)
        httpx = _httpx()
        self._http = httpx.AsyncClient(
            base_url=self.url, headers=self.headers, transport=transport, timeout=self.timeout_s
        )

    async def aclose(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.aclose()

    async def _request(
        self,
        method: str,
        path: str,
        *,
        wait_s: float = 0.0,
        ok: tuple[int, ...] = (200,),
        **kwargs: Any,
    ) -> httpx.Response:
        retryable = _retryable_exceptions()
        attempt = 0
        while True:
            try:
                response = await self._http.request(
                    method, path, timeout=self._timeout(wait_s), **kwargs
                )
            except retryable as exc:
                if attempt >= self.retries:
                    raise ServiceUnavailableError(
                        f"{method} {self.url}{path}: {type(exc).__name__}: {exc} (after {attempt + 1} attempts)"
                    ) from exc
                await asyncio.sleep(
                    _retry_delay(None, attempt, self.backoff_s, self.max_retry_delay_s)
                )
                attempt += 1
                continue
            if response.status_code in RETRY_STATUSES and attempt < self.retries:
                await asyncio.sleep(
                    _retry_delay(response, attempt, self.backoff_s, self.max_retry_delay_s)
                )
                attempt += 1
                continue
            return self._check(response, ok)

    async def submit(
        self,
        scan: PathLike | bytes,
        *,
        jaw: str = "auto",
        formats: Iterable[str] | str = ("json", "glb"),
        filename: str | None = None,
        callback_url: str | None = None,
        idempotency_key: str | None = None,
        wait_s: float = 0.0,
    ) -> Job:
        """See :meth:`Client.submit`."""
        data, name = _scan_bytes(scan, filename)
        headers = {"Idempotency-Key": idempotency_key or str(uuid.uuid4()), **_wait_header(wait_s)}
        r = await self._request(
            "POST",
            "/v1/jobs",
            wait_s=wait_s,
            ok=(201, 202),
            headers=headers,
            files={"file": (name, data, "application/octet-stream")},
            data=_form(jaw, formats, callback_url),
        )
        return Job.from_dict(r.json())

    async def job(self, job_id: str, *, wait_s: float = 0.0) -> Job:
        """See :meth:`Client.job`."""
        r = await self._request(
            "GET", f"/v1/jobs/{job_id}", wait_s=wait_s, headers=_wait_header(wait_s)
        )
        return Job.from_dict(r.json())

    async def wait(self, job_id: str, *, timeout_s: float = 600.0, job: Job | None = None) -> Job:
        """See :meth:`Client.wait`."""
        deadline = time.monotonic() + timeout_s
        current = job or await self.job(job_id)
        while not current.terminal:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise JobTimeoutError(current, timeout_s)
            current = await self.job(job_id, wait_s=max(1.0, min(MAX_WAIT_S, remaining)))
        return current

    async def result(self, job_id: str) -> dict[str, Any]:
        """See :meth:`Client.result`."""
        r = await self._request("GET", f"/v1/jobs/{job_id}/result", params={"format": "json"})
        doc: dict[str, Any] = r.json()
        return doc

    async def result_glb(self, job_id: str) -> bytes:
        """See :meth:`Client.result_glb`."""
        r = await self._request("GET", f"/v1/jobs/{job_id}/result", params={"format": "glb"})
        return r.content

    async def cancel(self, job_id: str) -> Job | None:
        """See :meth:`Client.cancel`."""
        r = await self._request("DELETE", f"/v1/jobs/{job_id}", ok=(200, 202, 204))
        return None if r.status_code == 204 else Job.from_dict(r.json())

    async def jobs(
        self, *, limit: int = 20, state: str | None = None, cursor: str | None = None
    ) -> tuple[list[Job], str | None]:
        """See :meth:`Client.jobs`."""
        params: dict[str, Any] = {"limit": limit}
        if state:
            params["state"] = state
        if cursor:
            params["cursor"] = cursor
        doc = (await self._request("GET", "/v1/jobs", params=params)).json()
        return [Job.from_dict(j) for j in doc["items"]], doc.get("next_cursor")

    @overload
    async def segment(
        self,
        scan: PathLike | bytes,
        *,
        jaw: str = ...,
        wait: Literal[True] = ...,
        filename: str | None = ...,
        timeout_s: float = ...,
        idempotency_key: str | None = ...,
    ) -> Segmentation: ...

    @overload
    async def segment(
        self,
        scan: PathLike | bytes,
        *,
        jaw: str = ...,
        wait: Literal[False],
        filename: str | None = ...,
        timeout_s: float = ...,
        idempotency_key: str | None = ...,
    ) -> Job: ...

    async def segment(
        self,
        scan: PathLike | bytes,
        *,
        jaw: str = "auto",
        wait: bool = True,
        filename: str | None = None,
        timeout_s: float = 600.0,
        idempotency_key: str | None = None,
    ) -> Segmentation | Job:
        """See :meth:`Client.segment` (the local mesh is parsed in a thread)."""
        data, name = _scan_bytes(scan, filename)
        deadline = time.monotonic() + timeout_s
        job = await self.submit(
            data,
            jaw=jaw,
            formats=("json",),
            filename=name,
            idempotency_key=idempotency_key,
            wait_s=min(MAX_WAIT_S, timeout_s) if wait else 0.0,
        )
        if not wait:
            return job
        job = await self.wait(job.id, timeout_s=max(0.0, deadline - time.monotonic()), job=job)
        if job.state != "succeeded":
            raise JobFailedError(job)
        doc = await self.result(job.id)
        mesh = await asyncio.to_thread(_load_mesh, data, name)
        return segmentation_from_document(doc, mesh)


__all__ = [
    "AsyncClient",
    "Client",
    "Job",
    "JobFailedError",
    "JobTimeoutError",
    "ServiceError",
    "ServiceUnavailableError",
    "segmentation_from_document",
]
