"""The asyncio client, :class:`AsyncClient`: the :class:`~toothseg.client.sync.Client` API as
coroutines.
"""

from __future__ import annotations

import asyncio
import time
import uuid
from collections.abc import Iterable
from typing import TYPE_CHECKING, Any, Literal, overload

from toothseg.client.documents import Job, segmentation_from_document
from toothseg.client.errors import (
    JobFailedError,
    JobTimeoutError,
    ServiceUnavailableError,
)
from toothseg.client.transport import (
    MAX_WAIT_S,
    RETRY_STATUSES,
    PathLike,
    _Base,
    _ct_upload,
    _form,
    _httpx,
    _load_mesh,
    _reconstruction_upload,
    _retry_delay,
    _retryable_exceptions,
    _scan_bytes,
    _wait_header,
)

if TYPE_CHECKING:
    import httpx

    from toothseg.segmentation import Segmentation


class AsyncClient(_Base):
    """The :class:`Client` API as coroutines
    (``async with AsyncClient(url) as ts: await ts.segment(...)``).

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
                        f"{method} {self.url}{path}: {type(exc).__name__}: {exc} (after "
                        f"{attempt + 1} attempts)"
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

    async def submit_ct(
        self,
        volume: PathLike | bytes,
        *,
        jaw: str = "both",
        threshold_hu: float | None = None,
        formats: Iterable[str] | str = ("json", "glb"),
        filename: str | None = None,
        callback_url: str | None = None,
        idempotency_key: str | None = None,
        wait_s: float = 0.0,
    ) -> Job:
        """See :meth:`Client.submit_ct`."""
        upload = _ct_upload(
            volume,
            jaw=jaw,
            threshold_hu=threshold_hu,
            formats=formats,
            filename=filename,
            callback_url=callback_url,
        )
        headers = {"Idempotency-Key": idempotency_key or str(uuid.uuid4()), **_wait_header(wait_s)}
        r = await self._request(
            "POST", "/v1/ct", wait_s=wait_s, ok=(201, 202), headers=headers, **upload
        )
        return Job.from_dict(r.json())

    async def submit_reconstruction(
        self,
        volume: PathLike | bytes,
        *,
        optical: PathLike | bytes | None = None,
        segmentation_job: str | None = None,
        jaw: str | None = None,
        landmarks: Any = None,
        formats: Iterable[str] | str = ("json", "glb", "stl-zip"),
        filename: str | None = None,
        optical_filename: str | None = None,
        callback_url: str | None = None,
        idempotency_key: str | None = None,
        wait_s: float = 0.0,
    ) -> Job:
        """See :meth:`Client.submit_reconstruction`."""
        upload = _reconstruction_upload(
            volume,
            optical=optical,
            segmentation_job=segmentation_job,
            jaw=jaw,
            landmarks=landmarks,
            formats=formats,
            filename=filename,
            optical_filename=optical_filename,
            callback_url=callback_url,
        )
        headers = {"Idempotency-Key": idempotency_key or str(uuid.uuid4()), **_wait_header(wait_s)}
        r = await self._request(
            "POST", "/v1/reconstructions", wait_s=wait_s, ok=(201, 202), headers=headers, **upload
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
        return await self.result_bytes(job_id, "glb")

    async def result_stl_zip(self, job_id: str) -> bytes:
        """See :meth:`Client.result_stl_zip`."""
        return await self.result_bytes(job_id, "stl-zip")

    async def result_bytes(self, job_id: str, format: str) -> bytes:
        """See :meth:`Client.result_bytes`."""
        r = await self._request("GET", f"/v1/jobs/{job_id}/result", params={"format": format})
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
