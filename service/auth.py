"""Bearer API keys, stored as sha256 digests.

Hash a key for ``TOOTHSEG_API_KEYS``::

    python -m service.auth hash-key 'my-secret-key'
    # or: python -c "import hashlib,sys; print(hashlib.sha256(sys.argv[1].encode()).hexdigest())" KEY
"""

from __future__ import annotations

import hmac
import secrets
import sys

from fastapi import Request

from service.problems import ProblemError
from service.settings import ServiceSettings, hash_api_key


def principal_of(request: Request, settings: ServiceSettings) -> str:
    """The caller's identity: the digest of its key (``anonymous`` when auth is off).

    Raises 401 when auth is on and the bearer token is missing or unknown.
    """
    if not settings.auth_enabled:
        return "anonymous"
    header = request.headers.get("authorization", "")
    scheme, _, token = header.partition(" ")
    if scheme.lower() != "bearer" or not token.strip():
        raise ProblemError(
            401,
            "missing bearer token: send 'Authorization: Bearer <api key>'",
            code="unauthorized",
            headers={"WWW-Authenticate": 'Bearer realm="toothseg"'},
        )
    digest = hash_api_key(token.strip())
    ok = False
    for known in settings.api_keys:
        ok |= hmac.compare_digest(digest, known)
    if not ok:
        raise ProblemError(
            401,
            "invalid API key",
            code="unauthorized",
            headers={"WWW-Authenticate": 'Bearer realm="toothseg", error="invalid_token"'},
        )
    return digest[:16]


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["hash-key"] and len(argv) == 2:
        print(hash_api_key(argv[1]))
        return 0
    if argv[:1] == ["new-key"]:
        key = secrets.token_urlsafe(32)
        print(f"key:    {key}\nsha256: {hash_api_key(key)}")
        return 0
    print("usage: python -m service.auth hash-key KEY | new-key", file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
