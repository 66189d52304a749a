"""RFC 9457 problem documents, built without FastAPI: the API answers with them, the
workers store them on failed jobs."""

from __future__ import annotations

from http import HTTPStatus
from typing import Any

PROBLEM_BASE = "https://toothseg.dev/problems/"
PROBLEM_MEDIA_TYPE = "application/problem+json"

#: HTTP status of each toothseg error code
STATUS_OF_CODE = {
    "unsupported-format": 415,
    "mesh-format": 422,
    "invalid-mesh": 422,
    "mesh-too-large": 422,
    "not-a-jaw": 422,
    "unit-mismatch": 422,
    "invalid-clicks": 422,
    "partition-failed": 422,
    "model-error": 500,
    "toothseg-error": 422,
}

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
