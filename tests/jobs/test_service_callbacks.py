"""Callback allowlist (SSRF guard), signature over timestamp + body, and delivery with retries
against a loopback sink."""

from __future__ import annotations

import hashlib
import hmac
import time

import pytest

from toothseg_jobs.callbacks import DEFAULT_TOLERANCE_S, check_callback_url, deliver, sign, verify
from toothseg_service.testing import CallbackSink

SECRET = "callback-secret-0123456789"


@pytest.mark.parametrize(
    ("url", "allow", "ok"),
    [
        ("http://127.0.0.1:9000/x", ["127.0.0.1"], True),
        ("http://127.0.0.1:9000/x", ["127.0.0.1:9000"], True),
        ("http://127.0.0.1:9001/x", ["127.0.0.1:9000"], False),
        ("https://hooks.example.com/a", ["*.example.com"], True),
        ("https://example.com/a", ["*.example.com"], False),
        ("https://evil-example.com/a", ["*.example.com"], False),
        ("http://HOOKS.Example.COM./a", ["hooks.example.com"], True),
        ("http://169.254.169.254/latest", ["127.0.0.1"], False),
        ("http://localhost/x", ["127.0.0.1"], False),
        ("http://[::1]:8000/x", ["[::1]:8000"], True),
        ("ftp://127.0.0.1/x", ["127.0.0.1"], False),
        ("http://user:pw@127.0.0.1/x", ["127.0.0.1"], False),
        ("http://127.0.0.1/x", [], False),
        ("not a url", ["127.0.0.1"], False),
    ],
)
def test_allowlist(url: str, allow: list[str], ok: bool) -> None:
    why = check_callback_url(url, allow)
    assert (why is None) == ok, why
    if not ok:
        assert isinstance(why, str) and why


def test_signature_covers_timestamp_and_body() -> None:
    body = b'{"a": 1}'
    assert (
        sign(1700000000, body, "k")
        == "sha256=" + hmac.new(b"k", b"1700000000." + body, hashlib.sha256).hexdigest()
    )
    assert sign(1700000000, body, "k") != sign(1700000001, body, "k")  # the timestamp is signed
    assert sign(1700000000, body, "k") != sign(1700000000, body + b" ", "k")
    with pytest.raises(ValueError, match="empty"):
        sign(1700000000, body, "")


def test_verify_rejects_replays_tampering_and_stale_timestamps() -> None:
    body, now = b'{"event": "job.finished"}', 1_800_000_000
    ts = str(now)
    sig = sign(ts, body, SECRET)
    assert verify(body, ts, sig, SECRET, now=now)
    assert verify(body, ts, sig, SECRET, now=now + DEFAULT_TOLERANCE_S)
    assert not verify(body, ts, sig, SECRET, now=now + DEFAULT_TOLERANCE_S + 1)  # a replay, later
    assert not verify(
        body, str(now + 60), sig, SECRET, now=now
    )  # timestamp swapped, signature kept
    assert not verify(body + b" ", ts, sig, SECRET, now=now)
    assert not verify(body, ts, sig, SECRET + "x", now=now)
    assert not verify(body, None, sig, SECRET, now=now) and not verify(
        body, ts, None, SECRET, now=now
    )
    assert not verify(body, "-5", sig, SECRET, now=now)


def test_deliver_retries_then_succeeds() -> None:
    sink = CallbackSink(script=[503, 500])
    try:
        t0 = int(time.time())
        out = deliver(
            sink.url, b'{"x": 1}', SECRET, ["127.0.0.1"], attempts=4, backoff_s=0.05, timeout_s=5
        )
        assert out["state"] == "delivered" and out["attempts"] == 3 and out["last_status"] == 200
        assert len(sink.requests) == 3
        for r in sink.requests:
            ts = r["headers"]["x-toothseg-timestamp"]
            assert abs(int(ts) - t0) <= 5
            assert r["headers"]["x-toothseg-signature"] == sign(ts, b'{"x": 1}', SECRET)
            assert verify(r["body"], ts, r["headers"]["x-toothseg-signature"], SECRET)
    finally:
        sink.close()


@pytest.mark.parametrize("status", [301, 302, 303, 307, 308])
def test_redirects_are_final_not_retried(status: int) -> None:
    """Item 8: a redirect is neither followed nor retried (transport errors, 5xx, 408, 429 are)."""
    sink = CallbackSink(script=[status, status, status])
    try:
        out = deliver(
            sink.url, b"{}", SECRET, ["127.0.0.1"], attempts=3, backoff_s=0.05, timeout_s=5
        )
        assert out["state"] == "failed" and out["attempts"] == 1 and out["last_status"] == status
        assert len(sink.requests) == 1
    finally:
        sink.close()


@pytest.mark.parametrize("status", [408, 429, 500, 502])
def test_retryable_statuses(status: int) -> None:
    sink = CallbackSink(script=[status])
    try:
        out = deliver(
            sink.url, b"{}", SECRET, ["127.0.0.1"], attempts=3, backoff_s=0.05, timeout_s=5
        )
        assert out["state"] == "delivered" and out["attempts"] == 2
    finally:
        sink.close()


def test_deliver_gives_up_on_client_error_disallowed_host_and_empty_secret() -> None:
    sink = CallbackSink(script=[404, 404, 404])
    try:
        out = deliver(
            sink.url, b"{}", SECRET, ["127.0.0.1"], attempts=3, backoff_s=0.05, timeout_s=5
        )
        assert out["state"] == "failed" and out["attempts"] == 1 and out["last_status"] == 404
        out = deliver(
            sink.url, b"{}", SECRET, ["10.0.0.1"], attempts=3, backoff_s=0.05, timeout_s=5
        )
        assert (
            out["state"] == "failed" and out["attempts"] == 0 and "allowlist" in out["last_error"]
        )
        out = deliver(sink.url, b"{}", "", ["127.0.0.1"], attempts=3, backoff_s=0.05, timeout_s=5)
        assert out["state"] == "failed" and out["attempts"] == 0 and "secret" in out["last_error"]
        assert len(sink.requests) == 1
    finally:
        sink.close()
    # nobody listening: transport errors are retried, then reported
    out = deliver(
        "http://127.0.0.1:9/x",
        b"{}",
        SECRET,
        ["127.0.0.1"],
        attempts=2,
        backoff_s=0.05,
        timeout_s=2,
    )
    assert out["state"] == "failed" and out["attempts"] == 2 and out["last_error"]


def test_the_receiver_snippet_in_the_docs_verifies() -> None:
    """docs/SERVICE.md's verification snippet accepts a fresh delivery and refuses a stale one."""
    import re
    from pathlib import Path

    text = (Path(__file__).resolve().parents[2] / "docs" / "SERVICE.md").read_text()
    code = re.search(r"```python\n(import hashlib, hmac, time\n.*?)```", text, re.S)
    assert code is not None
    ns: dict = {}
    exec(code.group(1), ns)  # noqa: S102 - our own documentation
    body, now = b'{"event": "job.finished"}', int(time.time())
    assert ns["verify"](body, str(now), sign(now, body, SECRET), SECRET)
    assert not ns["verify"](body, str(now - 301), sign(now - 301, body, SECRET), SECRET)
    assert not ns["verify"](body + b"x", str(now), sign(now, body, SECRET), SECRET)
