"""Bearer API keys, stored as sha256 digests, and the caller's identity (:class:`Principal`).

Hash a key for ``TOOTHSEG_API_KEYS`` (tenants) or ``TOOTHSEG_ADMIN_API_KEYS`` (ops)::

    python -m toothseg_service.auth hash-key 'my-secret-key'
    # or, without the package:
    python -c "import hashlib,sys; print(hashlib.sha256(sys.argv[1].encode()).hexdigest())" KEY

Authentication runs in :class:`toothseg_service.guard.RequestGuard`, before any byte of the body
is read; the routes get the :class:`Principal` it found from ``request.scope["state"]``.
"""

from __future__ import annotations

import hmac
import secrets
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from fastapi import Request

from toothseg_jobs.problems import ProblemError
from toothseg_jobs.settings import ServiceSettings, hash_api_key

#: the principal of every request while auth is off (one tenant, sees everything)
ANONYMOUS = "anonymous"


@dataclass(frozen=True)
class Principal:
    """Who is calling.

    Attributes
    ----------
    id : str
        The tenant: the first 16 hex digits of the key's digest (``anonymous`` with auth off).
        Every job records the ``id`` of the key that created it.
    admin : bool
        An admin key (or auth off): sees and manages the jobs of every tenant.
    """

    id: str
    admin: bool = False

    def owns(self, job: Mapping[str, Any]) -> bool:
        """Whether this caller may see ``job`` (its own, or any job for an admin)."""
        return self.admin or job.get("principal") == self.id


def _matches(digest: str, known: list[str]) -> bool:
    ok = False
    for k in known:  # constant time in the position of the match
        ok |= hmac.compare_digest(digest, k)
    return ok


def authenticate(headers: Mapping[str, str], settings: ServiceSettings) -> Principal:
    """The principal of a request with these (lower-case) headers.

    Raises
    ------
    ProblemError
        401 when auth is on and the bearer token is missing or unknown.
    """
    if not settings.auth_enabled:
        return Principal(ANONYMOUS, admin=True)
    header = headers.get("authorization", "")
    scheme, _, token = header.partition(" ")
    if scheme.lower() != "bearer" or not token.strip():
        raise ProblemError(
            401,
            "missing bearer token: send 'Authorization: Bearer <api key>'",
            code="unauthorized",
            headers={"WWW-Authenticate": 'Bearer realm="toothseg"'},
        )
    digest = hash_api_key(token.strip())
    if _matches(digest, settings.admin_api_keys):
        return Principal(digest[:16], admin=True)
    if _matches(digest, settings.api_keys):
        return Principal(digest[:16], admin=False)
    raise ProblemError(
        401,
        "invalid API key",
        code="unauthorized",
        headers={"WWW-Authenticate": 'Bearer realm="toothseg", error="invalid_token"'},
    )


def principal_of(request: Request, settings: ServiceSettings) -> Principal:
    """The caller's principal: the one the guard found, or checked now (401 on a bad key)."""
    found = request.scope.get("state", {}).get("principal")
    if isinstance(found, Principal):
        return found
    return authenticate(request.headers, settings)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["hash-key"] and len(argv) == 2:
        print(hash_api_key(argv[1]))
        return 0
    if argv[:1] == ["new-key"]:
        key = secrets.token_urlsafe(32)
        print(f"key:    {key}\nsha256: {hash_api_key(key)}")
        return 0
    print("usage: python -m toothseg_service.auth hash-key KEY | new-key", file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
