"""RFC 9457 problem documents, built without FastAPI: the API answers with them, the
workers store them on failed jobs.
"""

from __future__ import annotations

from http import HTTPStatus
from typing import Any

from toothseg.errors import ToothSegError, error_classes

PROBLEM_BASE = "https://toothseg.dev/problems/"
PROBLEM_MEDIA_TYPE = "application/problem+json"

#: HTTP status of each toothseg error code, from the error classes themselves
#: (:attr:`toothseg.errors.ToothSegError.http_status`)
STATUS_OF_CODE: dict[str, int] = {cls.code: cls.http_status for cls in error_classes()}

_GENERIC_CODES = {
    400: "bad-request",
    401: "unauthorized",
    403: "forbidden",
    404: "not-found",
    405: "method-not-allowed",
    406: "not-acceptable",
    409: "conflict",
    413: "payload-too-large",
    415: "unsupported-media-type",
    422: "validation-error",
    429: "too-many-requests",
    500: "internal-error",
    503: "unavailable",
}


def problem(
    status: int, detail: str, code: str | None = None, title: str | None = None, **extra: Any
) -> dict[str, Any]:
    """A problem document (``type``, ``title``, ``status``, ``detail`` + extensions)."""
    code = code or _GENERIC_CODES.get(status, f"http-{status}")
    doc: dict[str, Any] = {
        "type": PROBLEM_BASE + code,
        "title": title or HTTPStatus(status).phrase,
        "status": status,
        "detail": detail,
    }
    doc.update({k: v for k, v in extra.items() if v is not None})
    return doc


class ProblemError(Exception):
    """Raise anywhere in a request to answer with a problem document."""

    def __init__(
        self,
        status: int,
        detail: str,
        code: str | None = None,
        title: str | None = None,
        headers: dict[str, str] | None = None,
        **extra: Any,
    ) -> None:
        super().__init__(detail)
        self.status = status
        self.doc = problem(status, detail, code, title, **extra)
        self.headers = headers or {}


def problem_of_error(exc: ToothSegError, detail: str | None = None, **extra: Any) -> dict[str, Any]:
    """The problem document of a library input error: its class's ``http_status`` and
    ``code``, the class name as title, ``detail`` (default ``str(exc)``).
    """
    return problem(
        exc.http_status,
        detail if detail is not None else (str(exc) or type(exc).__name__),
        code=exc.code,
        title=type(exc).__name__,
        **extra,
    )
