"""The outermost request guard: authentication before the body, body limits, slow bodies.

:class:`RequestGuard` is a pure ASGI middleware that runs before FastAPI reads a byte of
the request body:

1. **Authentication.** ``/v1/*`` (and the health routes when ``open_health`` is off) need
   a valid bearer key; a request without one gets 401 at once, its body unread.
2. **Body limit per route** (:func:`body_limit`): uploads ``max_upload_bytes`` (a CT volume
   ``max_volume_upload_bytes``; a reconstruction's volume and scan, both),
   ``PUT /v1/meshes/{id}/labels`` ``max_labels_bytes``, everything else ``max_json_bytes``.
   A ``Content-Length`` above it gets 413 before the body is read; a body that streams
   past it (chunked, or lying about its length) gets 413 the moment it crosses it.
3. **Slow bodies.** While the body is incomplete, a read that brings no byte for
   ``body_timeout_s`` gets 408, and after that grace period the body must keep an average
   of ``min_upload_bytes_per_s``.

Every answer is RFC 9457 problem+json with ``Connection: close`` (the rest of the body is
never read), and the application's own later messages are dropped.
"""

from __future__ import annotations

import asyncio
import json
import re
import time
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from toothseg_jobs.problems import PROBLEM_MEDIA_TYPE, ProblemError
from toothseg_jobs.settings import ServiceSettings
from toothseg_service.auth import authenticate

_UPLOAD_ROUTES = {("POST", "/v1/jobs"), ("POST", "/v1/meshes")}
#: the upload routes of a CT volume, and the job kind each one queues
_VOLUME_ROUTES = {"/v1/ct": "ct", "/v1/reconstructions": "reconstruction"}
_LABELS_RE = re.compile(r"^/v1/meshes/[^/]+/labels/?$")
_HEALTH = {"/livez", "/readyz", "/metrics"}
_DIGITS = re.compile(rb"^[0-9]{1,19}$")


def body_limit(method: str, path: str, settings: ServiceSettings) -> int:
    """The largest request body (bytes) accepted on ``method path``."""
    if method == "POST" and (path.rstrip("/") or "/") in _VOLUME_ROUTES:
        from toothseg_service.admission import upload_limit

        return upload_limit(settings, _VOLUME_ROUTES[path.rstrip("/")])
    if (method, path.rstrip("/") or "/") in _UPLOAD_ROUTES:
        return int(settings.max_upload_bytes)
    if method == "PUT" and _LABELS_RE.match(path):
        return int(settings.max_labels_bytes)
    return int(settings.max_json_bytes)


def needs_key(path: str, settings: ServiceSettings) -> bool:
    """Whether ``path`` needs a bearer key (auth on): the API, and health unless it is open."""
    if not settings.auth_enabled:
        return False
    if path.startswith("/v1/") or path == "/v1":
        return True
    return path in _HEALTH and not settings.open_health


def too_large(limit: int) -> ProblemError:
    return ProblemError(
        413,
        f"request body exceeds this route's limit of {limit} bytes",
        code="payload-too-large",
        max_body_bytes=limit,
    )


async def send_problem(send: Send, exc: ProblemError, instance: str, close: bool = True) -> None:
    """Answer ``exc`` as problem+json (``Connection: close`` unless ``close`` is False)."""
    doc = dict(exc.doc)
    doc.setdefault("instance", instance)
    body = json.dumps(doc).encode()
    headers = [
        (b"content-type", PROBLEM_MEDIA_TYPE.encode()),
        (b"content-length", str(len(body)).encode()),
    ]
    headers += [(k.lower().encode("latin-1"), v.encode("latin-1")) for k, v in exc.headers.items()]
    if close:
        headers.append((b"connection", b"close"))
    await send({"type": "http.response.start", "status": exc.status, "headers": headers})
    await send({"type": "http.response.body", "body": body, "more_body": False})


class RequestGuard:
    """Pure ASGI middleware: see the module docstring."""

    def __init__(self, app: ASGIApp, settings: ServiceSettings) -> None:
        self.app = app
        self.settings = settings

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        settings = self.settings
        path, method = scope["path"], scope["method"]
        raw = scope.get("headers") or []
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in raw}
        cl_raw = next((v for k, v in raw if k.lower() == b"content-length"), None)
        has_body = cl_raw not in (None, b"0") or "transfer-encoding" in headers
        if needs_key(path, settings):
            try:
                principal = authenticate(headers, settings)
            except ProblemError as exc:
                await send_problem(send, exc, path, close=has_body)
                return
            scope.setdefault("state", {})["principal"] = principal
        limit = body_limit(method, path, settings)
        if cl_raw is not None:
            if not _DIGITS.match(cl_raw.strip()):
                await send_problem(
                    send,
                    ProblemError(
                        400, "Content-Length must be a non-negative integer", code="bad-request"
                    ),
                    path,
                )
                return
            if int(cl_raw) > limit:
                await send_problem(send, too_large(limit), path)
                return

        state: dict[str, Any] = {"responded": False, "started": False, "received": 0, "done": False}
        t0 = time.monotonic()

        async def guarded_send(message: Message) -> None:
            if state["responded"]:
                return  # we answered already; drop what the app sends after the fact
            if message["type"] == "http.response.start":
                state["started"] = True
            await send(message)

        async def refuse(exc: ProblemError) -> Message:
            if not state["started"] and not state["responded"]:
                state["responded"] = True
                await send_problem(send, exc, path)
            state["responded"] = True
            return {"type": "http.disconnect"}

        async def guarded_receive() -> Message:
            if state["responded"]:
                return {"type": "http.disconnect"}
            if state["done"]:
                return await receive()  # body complete: only disconnect notices from here on
            try:
                message = await asyncio.wait_for(receive(), timeout=settings.body_timeout_s)
            except TimeoutError:
                return await refuse(
                    ProblemError(
                        408,
                        f"the request body sent nothing for {settings.body_timeout_s:g} s",
                        code="request-timeout",
                    )
                )
            if message["type"] != "http.request":
                return message
            state["received"] += len(message.get("body", b""))
            if state["received"] > limit:
                return await refuse(too_large(limit))
            if not message.get("more_body", False):
                state["done"] = True
                return message
            elapsed = time.monotonic() - t0
            rate = settings.min_upload_bytes_per_s
            if rate and elapsed > settings.body_timeout_s and state["received"] < rate * elapsed:
                return await refuse(
                    ProblemError(
                        408,
                        f"the request body arrives at {state['received'] / elapsed:.0f} "
                        f"bytes/s, below the server's minimum of {rate} bytes/s",
                        code="request-timeout",
                    )
                )
            return message

        await self.app(scope, guarded_receive, guarded_send)


__all__ = ["RequestGuard", "body_limit", "needs_key", "send_problem", "too_large"]
