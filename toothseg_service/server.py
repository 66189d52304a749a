"""How ``toothseg serve`` runs uvicorn so that it is safe without a reverse proxy.

:class:`GuardedH11Protocol` is uvicorn's h11 protocol with three additions:

- **Header timeout.** A connection must deliver a request's complete headers within
  ``header_timeout_s`` of its first byte (or of the connection itself); otherwise it gets
  408 and is closed.  Idle keep-alive connections close after uvicorn's
  ``timeout_keep_alive`` (5 s).
- **Connection cap.** Beyond ``max_connections`` open connections, a new one gets 503
  with ``Retry-After`` and is closed at once, so file descriptors stay bounded.
- **problem+json for malformed requests.** What h11 refuses (``Content-Length: -1``, a
  bad request line, over-long headers) gets an RFC 9457 400 instead of plain text.

The body read timeout and the minimum upload rate are enforced per request by
:class:`toothseg_service.guard.RequestGuard`.
"""

from __future__ import annotations

import asyncio
import json
from typing import Any

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

from toothseg_jobs.problems import PROBLEM_MEDIA_TYPE, problem
from toothseg_jobs.settings import ServiceSettings

#: the largest request head (request line + headers) accepted, bytes
MAX_HEADER_BYTES = 32 * 1024


def _raw_problem(
    status: int, detail: str, code: str, extra_headers: list[tuple[str, str]] | None = None
) -> bytes:
    body = json.dumps(problem(status, detail, code=code)).encode()
    phrase = {
        400: "Bad Request",
        408: "Request Timeout",
        431: "Request Header Fields Too Large",
        503: "Service Unavailable",
    }[status]
    lines = [
        f"HTTP/1.1 {status} {phrase}",
        f"content-type: {PROBLEM_MEDIA_TYPE}",
        f"content-length: {len(body)}",
        "connection: close",
    ]
    lines += [f"{k}: {v}" for k, v in extra_headers or []]
    return ("\r\n".join(lines) + "\r\n\r\n").encode("latin-1") + body


class GuardedH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with a header timeout, a connection cap and problem+json 400s."""

    settings: ServiceSettings  # set by :func:`protocol_class`
    max_connections: int  # the cap in force: ``settings.max_connections``, below the fd limit

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._header_timer: asyncio.TimerHandle | None = None
        self._in_request = False

    # --- connection cap and header timeout ------------------------------------------------------
    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        if len(self.connections) > self.max_connections:
            self.logger.warning(
                "connection cap (%d) reached; refusing a connection", self.max_connections
            )
            transport.write(
                _raw_problem(
                    503,
                    f"the server has {self.max_connections} open connections; retry later",
                    "too-many-connections",
                    [("retry-after", str(self.settings.retry_after_s))],
                )
            )
            transport.close()
            return
        self._arm_header_timer()

    def _arm_header_timer(self) -> None:
        if self._header_timer is None:
            self._header_timer = self.loop.call_later(
                self.settings.header_timeout_s, self._header_timeout
            )

    def _disarm_header_timer(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def _header_timeout(self) -> None:
        self._header_timer = None
        if self.transport.is_closing():
            return
        self.logger.info(
            "request headers not complete within %gs; closing", self.settings.header_timeout_s
        )
        self.transport.write(
            _raw_problem(
                408,
                "the request headers were not complete within "
                f"{self.settings.header_timeout_s:g} s",
                "request-timeout",
            )
        )
        self.transport.close()

    def data_received(self, data: bytes) -> None:
        # a new request starts when no request is in progress: its headers are on the clock
        if self.cycle is None or self.cycle.response_complete:
            if self.conn.their_state is h11.IDLE:
                self._arm_header_timer()
        super().data_received(data)
        if self.conn.their_state is not h11.IDLE:
            self._disarm_header_timer()  # h11 has parsed the head of the request

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm_header_timer()
        super().connection_lost(exc)

    # --- malformed requests ---------------------------------------------------------------------
    def send_400_response(self, msg: str) -> None:
        detail = (
            "malformed HTTP request: bad request line, bad header or Content-Length, "
            f"or a request head over {MAX_HEADER_BYTES} bytes"
        )
        self._disarm_header_timer()
        if not self.transport.is_closing():
            self.transport.write(_raw_problem(400, detail, "bad-request"))
            self.transport.close()


#: file descriptors kept free of connections (store, logs, uploads, worker pipes)
FD_RESERVE = 128


def connection_cap(settings: ServiceSettings, raise_fd_limit: bool = False) -> int:
    """``max_connections``, lowered if needed to stay :data:`FD_RESERVE` below the process's
    file-descriptor limit (raised to its hard limit first when ``raise_fd_limit``), so the
    cap, not ``EMFILE``, is what refuses a flood of connections."""
    try:
        import resource

        soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
        if (
            raise_fd_limit
            and soft != resource.RLIM_INFINITY
            and (hard == resource.RLIM_INFINITY or soft < hard)
        ):
            target = 65536 if hard == resource.RLIM_INFINITY else min(hard, 65536)
            if target > soft:
                resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
                soft = target
    except (ImportError, ValueError, OSError):
        return int(settings.max_connections)
    if soft == resource.RLIM_INFINITY:
        return int(settings.max_connections)
    return max(1, min(int(settings.max_connections), int(soft) - FD_RESERVE))


def protocol_class(
    settings: ServiceSettings, max_connections: int | None = None
) -> type[GuardedH11Protocol]:
    """:class:`GuardedH11Protocol` bound to ``settings`` (and a connection cap)."""
    cap = int(max_connections if max_connections is not None else settings.max_connections)
    return type(
        "ToothSegH11Protocol", (GuardedH11Protocol,), {"settings": settings, "max_connections": cap}
    )


def uvicorn_config(app: Any, settings: ServiceSettings, log_level: str = "info") -> Any:
    """The uvicorn ``Config`` of ``toothseg serve``."""
    import logging

    import uvicorn

    cap = connection_cap(settings, raise_fd_limit=True)
    if cap < settings.max_connections:
        logging.getLogger("toothseg.service").warning(
            "connection cap lowered from %d to %d by the file-descriptor limit",
            settings.max_connections,
            cap,
        )
    return uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        http=protocol_class(settings, cap),  # type: ignore[arg-type]
        log_level=log_level,
        access_log=log_level == "debug",
        timeout_graceful_shutdown=10,
        timeout_keep_alive=5,
        h11_max_incomplete_event_size=MAX_HEADER_BYTES,
        proxy_headers=True,
        server_header=False,
    )


def run(app: Any, settings: ServiceSettings, log_level: str = "info") -> None:
    """Serve ``app`` until interrupted.

    On shutdown the requests waiting with ``Prefer: wait`` answer at once with their job's
    current state, before uvicorn waits for open requests (``timeout_graceful_shutdown``).
    """
    import uvicorn

    class _Server(uvicorn.Server):
        async def shutdown(self, sockets: Any = None) -> None:
            waiters = getattr(getattr(app, "state", None), "job_waiters", None)
            if waiters is not None:
                waiters.release_all()
            await super().shutdown(sockets)

    _Server(uvicorn_config(app, settings, log_level)).run()
