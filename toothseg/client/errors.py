"""The client's exceptions: :class:`ServiceError` (an error answer, or none) and its
subclasses, each carrying the server's RFC 9457 problem document.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import httpx

    from toothseg.client.documents import Job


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
        """The problem's code: the last part of its ``type`` (``mesh-format``, ...)."""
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
