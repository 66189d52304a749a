"""Job-finished callbacks: allowlist (SSRF guard), HMAC signature, delivery with retries.

Signature (the scheme Stripe documents): for each delivery attempt the sender takes the
current Unix time ``t`` and sends

- ``X-ToothSeg-Timestamp: <t>``
- ``X-ToothSeg-Signature: sha256=<hex HMAC-SHA256(secret, f"{t}." + raw body)>``

so a receiver that checks the signature *and* that ``t`` is within its tolerance window
(:data:`DEFAULT_TOLERANCE_S`) rejects replays of an old delivery.  :func:`verify` is the
receiver's check.
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import json
import logging
import time
import urllib.error
import urllib.request
from typing import Any
from urllib.parse import urlsplit

log = logging.getLogger("toothseg.worker.callbacks")

SIGNATURE_HEADER = "X-ToothSeg-Signature"
TIMESTAMP_HEADER = "X-ToothSeg-Timestamp"
#: how far a receiver should accept a timestamp from its own clock (seconds)
DEFAULT_TOLERANCE_S = 300
#: statuses that are retried; every other non-2xx answer (3xx included) is final
RETRY_STATUSES = (408, 429)


def sign(timestamp: int | str, body: bytes, secret: str) -> str:
    """``sha256=<hex HMAC-SHA256(secret, f"{timestamp}." + body)>``, the X-ToothSeg-Signature value.

    Raises
    ------
    ValueError
        An empty secret (a signature under the key ``""`` proves nothing).
    """
    if not secret:
        raise ValueError("refusing to sign with an empty callback secret")
    msg = str(int(timestamp)).encode("ascii") + b"." + body
    return "sha256=" + hmac.new(secret.encode("utf-8"), msg, hashlib.sha256).hexdigest()


def verify(
    body: bytes,
    timestamp: str | None,
    signature: str | None,
    secret: str,
    tolerance_s: float = DEFAULT_TOLERANCE_S,
    now: float | None = None,
) -> bool:
    """A receiver's check of one delivery: the signature matches and the timestamp is fresh.

    Parameters
    ----------
    body : bytes
        The raw request body, exactly as received.
    timestamp, signature : str or None
        The ``X-ToothSeg-Timestamp`` and ``X-ToothSeg-Signature`` headers.
    secret : str
        ``TOOTHSEG_CALLBACK_SECRET``.
    tolerance_s : float
        Largest accepted distance between the timestamp and ``now``.
    """
    if not timestamp or not signature or not secret or not timestamp.isdigit():
        return False
    now = time.time() if now is None else now
    if abs(now - int(timestamp)) > tolerance_s:
        return False
    return hmac.compare_digest(signature, sign(timestamp, body, secret))


def check_callback_url(url: str, allowlist: list[str]) -> str | None:
    """Why ``url`` may not be called back, or None when it may.

    An allowlist entry is ``host``, ``host:port`` or ``*.domain`` (any subdomain).
    Hosts compare case-insensitively; IP literals compare as addresses.
    """
    if not allowlist:
        return "callbacks are disabled on this server (no callback_allowlist configured)"
    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError as exc:
        return f"callback_url is not a valid URL: {exc}"
    if parts.scheme not in ("http", "https"):
        return "callback_url must be an http or https URL"
    host = (parts.hostname or "").lower().rstrip(".")
    if not host:
        return "callback_url has no host"
    if parts.username or parts.password:
        return "callback_url must not carry credentials"
    port = port or (443 if parts.scheme == "https" else 80)
    for entry in allowlist:
        entry = entry.strip().lower()
        if not entry:
            continue
        e_host, e_port = entry, None
        if entry.startswith("["):  # [v6]:port
            e_host, _, rest = entry[1:].partition("]")
            e_port = int(rest[1:]) if rest.startswith(":") else None
        elif entry.count(":") == 1:
            e_host, p = entry.split(":")
            e_port = int(p)
        if e_port is not None and e_port != port:
            continue
        if e_host.startswith("*."):
            if host.endswith(e_host[1:]) and host != e_host[2:]:
                return None
            continue
        if _same_host(host, e_host):
            return None
    return f"callback host {host}:{port} is not in the server's callback_allowlist"


def _same_host(a: str, b: str) -> bool:
    try:
        return ipaddress.ip_address(a) == ipaddress.ip_address(b)
    except ValueError:
        return a == b


class _NoRedirect(urllib.request.HTTPRedirectHandler):
    def redirect_request(self, *args: Any, **kwargs: Any) -> None:  # never follow redirects
        return None


_opener = urllib.request.build_opener(_NoRedirect)


def post_once(url: str, body: bytes, secret: str, timeout_s: float) -> int:
    """POST ``body`` once; returns the HTTP status (raises OSError on transport errors)."""
    ts = int(time.time())  # fresh for every attempt: the signature covers it
    headers = {
        "Content-Type": "application/json",
        "User-Agent": "ToothSeg-Callback/1",
        TIMESTAMP_HEADER: str(ts),
        SIGNATURE_HEADER: sign(ts, body, secret),
    }
    req = urllib.request.Request(url, data=body, headers=headers, method="POST")
    try:
        with _opener.open(req, timeout=timeout_s) as resp:
            return int(resp.status)
    except urllib.error.HTTPError as exc:
        return int(exc.code)


def callback_body(job_view: dict[str, Any]) -> bytes:
    return json.dumps({"event": "job.finished", "job": job_view}, sort_keys=True).encode("utf-8")


def deliver(
    url: str,
    body: bytes,
    secret: str,
    allowlist: list[str],
    attempts: int,
    backoff_s: float,
    timeout_s: float,
) -> dict[str, Any]:
    """Deliver with exponential backoff.

    A 2xx answer is success.  Transport errors, 5xx, 408 and 429 are retried; any other
    answer (redirects included: they are never followed) is final.

    Returns ``{"state": "delivered"|"failed", "attempts": n, "last_status": int|None,
    "last_error": str|None}``.
    """
    why = check_callback_url(url, allowlist)
    if not why and not secret:
        why = "no callback secret is configured; refusing to send an unsigned callback"
    if why:
        return {
            "url": url,
            "state": "failed",
            "attempts": 0,
            "last_status": None,
            "last_error": why,
        }
    status: int | None = None
    err: str | None = None
    for i in range(attempts):
        try:
            status = post_once(url, body, secret, timeout_s)
            err = None
            if 200 <= status < 300:
                return {
                    "url": url,
                    "state": "delivered",
                    "attempts": i + 1,
                    "last_status": status,
                    "last_error": None,
                }
            if status < 500 and status not in RETRY_STATUSES:
                break  # 3xx and 4xx are final
        except OSError as exc:
            status, err = None, f"{type(exc).__name__}: {exc}"
        if i + 1 < attempts:
            time.sleep(backoff_s * (2**i))
    return {
        "url": url,
        "state": "failed",
        "attempts": i + 1,
        "last_status": status,
        "last_error": err,
    }
