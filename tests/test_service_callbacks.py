"""Callback allowlist (SSRF guard), signature and delivery with retries against a loopback sink."""

from __future__ import annotations

import hashlib
import hmac

import pytest

from service.testing import CallbackSink
from worker.callbacks import check_callback_url, deliver, sign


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


def test_signature_is_hmac_sha256() -> None:
    body = b'{"a": 1}'
    assert sign(body, "k") == "sha256=" + hmac.new(b"k", body, hashlib.sha256).hexdigest()
    assert sign(body, "k") != sign(body + b" ", "k")


def test_deliver_retries_then_succeeds() -> None:
    sink = CallbackSink(script=[503, 500])
    try:
        out = deliver(sink.url, b'{"x": 1}', "s", ["127.0.0.1"], attempts=4, backoff_s=0.05, timeout_s=5)
        assert out["state"] == "delivered" and out["attempts"] == 3 and out["last_status"] == 200
        assert len(sink.requests) == 3
        assert all(r["headers"]["x-toothseg-signature"] == sign(b'{"x": 1}', "s") for r in sink.requests)
    finally:
        sink.close()


def test_deliver_gives_up_on_client_error_and_on_disallowed_host() -> None:
    sink = CallbackSink(script=[404, 404, 404])
    try:
        out = deliver(sink.url, b"{}", "s", ["127.0.0.1"], attempts=3, backoff_s=0.05, timeout_s=5)
        assert out["state"] == "failed" and out["attempts"] == 1 and out["last_status"] == 404
        out = deliver(sink.url, b"{}", "s", ["10.0.0.1"], attempts=3, backoff_s=0.05, timeout_s=5)
        assert out["state"] == "failed" and out["attempts"] == 0 and "allowlist" in out["last_error"]
        assert len(sink.requests) == 1
    finally:
        sink.close()
    # nobody listening: transport errors are retried, then reported
    out = deliver("http://127.0.0.1:9/x", b"{}", "s", ["127.0.0.1"], attempts=2, backoff_s=0.05, timeout_s=2)
    assert out["state"] == "failed" and out["attempts"] == 2 and out["last_error"]
