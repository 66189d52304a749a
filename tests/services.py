"""Helpers for the tests that talk to real services."""

from __future__ import annotations

from typing import Any

import pytest


def redis_or_skip(db: int) -> Any:
    """A client for database ``db`` of the Redis on 127.0.0.1:6379; skips the test without one."""
    import redis

    r = redis.Redis(host="127.0.0.1", port=6379, db=db, socket_connect_timeout=1)
    try:
        r.ping()
    except redis.RedisError:
        pytest.skip("no Redis server on 127.0.0.1:6379")
    return r
