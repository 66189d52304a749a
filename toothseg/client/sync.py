"""The blocking client, :class:`Client`."""

from __future__ import annotations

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
                        f"{method} {self.url}{path}: {type(exc).__name__}: {exc} (after "
                        f"{attempt + 1} attempts)"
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

    def submit_ct(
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
        """``POST /v1/ct``: upload a CT / CBCT volume; every tooth as its own closed mesh.

        Parameters
        ----------
        volume : str, Path or bytes
            A NIfTI (``.nii``, ``.nii.gz``), NRRD (``.nrrd``) file or a zip of one DICOM
            series (or its bytes, with ``filename`` naming its format).
        jaw : {"both", "upper", "lower"}
            Which teeth to return.
        threshold_hu : float, optional
            Tooth threshold in HU (default: from the volume's histogram).
        formats : iterable of str or str
            ``json`` and / or ``glb``.
        callback_url, idempotency_key, wait_s
            As for :meth:`submit`.

        Returns
        -------
        Job
            ``kind`` ``ct``; :meth:`wait` for it, then :meth:`result` (the JSON) and
            :meth:`result_glb`.

        Raises
        ------
        ServiceError
            The service refused the upload (``volume-format``, ``volume-too-large``, ...).
        """
        upload = _ct_upload(
            volume,
            jaw=jaw,
            threshold_hu=threshold_hu,
            formats=formats,
            filename=filename,
            callback_url=callback_url,
        )
        headers = {"Idempotency-Key": idempotency_key or str(uuid.uuid4()), **_wait_header(wait_s)}
        r = self._request("POST", "/v1/ct", wait_s=wait_s, ok=(201, 202), headers=headers, **upload)
        return Job.from_dict(r.json())

    def submit_reconstruction(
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
        """``POST /v1/reconstructions``: complete teeth (optical crown, CT root) from a CT
        volume and an intraoral scan, in the scan's frame.

        Parameters
        ----------
        volume : str, Path or bytes
            The CT volume, as for :meth:`submit_ct` (``filename`` names the format of bytes).
        optical : str, Path or bytes, optional
            The intraoral scan (STL, PLY, OBJ, OFF, GLB, VTP; bytes need
            ``optical_filename``).  Exactly one of ``optical`` and ``segmentation_job``.
        segmentation_job : str, optional
            The id of a succeeded segmentation job of the same API key (submitted with the
            ``glb`` format): its scan is the optical scan.
        jaw : {"upper", "lower"}, optional
            The scanned jaw (default: the CT jaw that fits better).
        landmarks : optional
            Start of the registration, at least 3 CT/optical point pairs: JSON text, a
            :class:`~pathlib.Path` of a JSON file, ``{"pairs": [{"ct": [x, y, z],
            "optical": [x, y, z]}, ...]}``, a list of pairs, or a ``(ct, optical)`` pair of
            (k, 3) arrays (what :func:`toothseg.ct.complete.load_landmarks` returns).
        formats : iterable of str or str
            Any of ``json``, ``glb`` and ``stl-zip``.
        callback_url, idempotency_key, wait_s
            As for :meth:`submit`.

        Returns
        -------
        Job
            ``kind`` ``reconstruction``; :meth:`wait` for it, then :meth:`result` (the JSON:
            registration, teeth, timings), :meth:`result_glb` and :meth:`result_stl_zip`.

        Raises
        ------
        ValueError
            Both or neither of ``optical`` and ``segmentation_job``.
        ServiceError
            The service refused the upload (``validation-error`` for bad landmarks,
            ``job-not-found`` for a segmentation job it does not know for this key, ...).
        """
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
        r = self._request(
            "POST", "/v1/reconstructions", wait_s=wait_s, ok=(201, 202), headers=headers, **upload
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
        """``GET /v1/jobs/{id}/result?format=json``: the Teeth3DS document of a segmentation
        (a CT job's measurements, a reconstruction's registration and teeth).
        """
        r = self._request("GET", f"/v1/jobs/{job_id}/result", params={"format": "json"})
        doc: dict[str, Any] = r.json()
        return doc

    def result_glb(self, job_id: str) -> bytes:
        """``GET /v1/jobs/{id}/result?format=glb``: the coloured mesh (binary glTF) of a
        segmentation (a CT job's or a reconstruction's teeth, nodes ``tooth_NN``).
        """
        return self.result_bytes(job_id, "glb")

    def result_stl_zip(self, job_id: str) -> bytes:
        """``GET /v1/jobs/{id}/result?format=stl-zip``: a reconstruction's zip of
        ``tooth_NN.stl`` files.
        """
        return self.result_bytes(job_id, "stl-zip")

    def result_bytes(self, job_id: str, format: str) -> bytes:
        """``GET /v1/jobs/{id}/result?format=...``: any result file of a job, as bytes.

        Parameters
        ----------
        job_id : str
        format : {"json", "glb", "stl-zip"}

        Raises
        ------
        ServiceError
            409 ``job-not-finished`` / ``job-has-no-result``, 404 ``format-not-requested``.
        """
        return self._request("GET", f"/v1/jobs/{job_id}/result", params={"format": format}).content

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
