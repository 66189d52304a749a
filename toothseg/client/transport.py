"""What the sync and async clients share: httpx (imported on first use), retry delays, the
upload form and headers, and :class:`_Base` (URL, key, timeouts, retry settings).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from toothseg.client.errors import ServiceError

if TYPE_CHECKING:
    import httpx

#: the longest ``Prefer: wait`` the service honours (seconds)
MAX_WAIT_S = 60

#: HTTP statuses retried after their ``Retry-After`` (or the backoff)
RETRY_STATUSES = (503,)

PathLike = str | Path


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
                "filename is required when the scan is given as bytes (its extension "
                "names the format)"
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
