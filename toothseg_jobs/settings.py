"""The one settings class of a ToothSeg server or worker process.

:class:`ServiceSettings` subclasses :class:`toothseg.config.PipelineSettings`, so a
single pydantic-settings object (environment prefix ``TOOTHSEG_``) configures the
pipeline, the HTTP API, the job store and the workers.  List-valued fields take
JSON in the environment, e.g. ``TOOTHSEG_API_KEYS='["<sha256 hex>"]'`` or a comma
separated string (``TOOTHSEG_CALLBACK_ALLOWLIST=127.0.0.1,hooks.example.com``).
"""

from __future__ import annotations

import hashlib
from functools import lru_cache
from pathlib import Path
from typing import Annotated, Any

from pydantic import Field, field_validator, model_validator
from pydantic_settings import NoDecode, SettingsConfigDict

from toothseg.config import PipelineSettings


def _split_list(value: Any) -> Any:
    """Accept JSON lists, comma separated strings or python lists."""
    if isinstance(value, str):
        text = value.strip()
        if text.startswith("["):
            import json

            return json.loads(text)
        return [v.strip() for v in text.split(",") if v.strip()]
    return value


#: shortest callback secret accepted while callbacks are enabled
MIN_CALLBACK_SECRET = 16


def hash_api_key(key: str) -> str:
    """The sha256 hex digest under which an API key is stored in ``api_keys``."""
    return hashlib.sha256(key.encode("utf-8")).hexdigest()


class ServiceSettings(PipelineSettings):
    """Settings of the API server, the job store and the workers."""

    model_config = SettingsConfigDict(env_prefix="TOOTHSEG_", extra="ignore")

    # --- where things live -------------------------------------------------------------------
    data_dir: Path = Field(
        default=Path("./toothseg-data"),
        description="Storage root shared by API and workers: uploads, results, the SQLite store.",
    )
    broker_url: str | None = Field(
        default=None,
        description="Celery broker (redis://...). Unset = embedded mode (in-process pool + "
        "SQLite).",
    )
    store_url: str | None = Field(
        default=None,
        description="Job store: sqlite:///path or redis://host:port/db. Default: SQLite in "
        "data_dir (embedded) or the broker's Redis (scale-out).",
    )
    redis_prefix: str = Field(default="toothseg:", description="Key prefix of the Redis job store.")

    # --- HTTP ----------------------------------------------------------------------------------
    host: str = Field(default="127.0.0.1", description="Bind address of `toothseg serve`.")
    port: int = Field(default=8000, ge=0, le=65535, description="Port of `toothseg serve`.")
    public_url: str | None = Field(
        default=None, description="External base URL used in Location headers (default: request's)."
    )
    max_upload_bytes: int = Field(
        default=200 * 1024 * 1024,
        ge=1024,
        description="Larger request bodies get 413 while streaming.",
    )
    max_volume_upload_bytes: int = Field(
        default=1024 * 1024 * 1024,
        ge=1024,
        description="Body limit of POST /v1/ct (a CT volume); larger bodies get 413 while "
        "streaming.",
    )
    max_volume_voxels: int = Field(
        default=180_000_000,
        ge=1,
        description="CT volumes with more voxels are refused: at upload from the header "
        "(422 volume-too-large), and again by the worker when it reads the volume.",
    )
    max_json_bytes: int = Field(
        default=1024 * 1024,
        ge=1024,
        description="Body limit of the JSON routes (partitions, everything but uploads and "
        "labels); checked against Content-Length and while the body streams.",
    )
    max_labels_bytes: int = Field(
        default=16 * 1024 * 1024, ge=1024, description="Body limit of PUT /v1/meshes/{id}/labels."
    )
    header_timeout_s: float = Field(
        default=10.0,
        gt=0,
        description="A connection must send a request's complete headers within this.",
    )
    body_timeout_s: float = Field(
        default=10.0,
        gt=0,
        description="A request body that sends no byte for this long gets 408; also the grace "
        "period before min_upload_bytes_per_s applies.",
    )
    min_upload_bytes_per_s: int = Field(
        default=8192,
        ge=0,
        description="Average rate a request body must keep after body_timeout_s (0 = no minimum); "
        "slower bodies get 408.",
    )
    max_connections: int = Field(
        default=1000,
        ge=1,
        description="Open connections beyond this are answered 503 and closed at once.",
    )
    max_queue_depth: int = Field(
        default=100, ge=1, description="Queued jobs beyond this get 503 with Retry-After."
    )
    retry_after_s: int = Field(default=2, ge=1, description="Retry-After sent with 202 and 503.")
    list_page_max: int = Field(default=100, ge=1, description="Largest page of GET /v1/jobs.")
    wait_recheck_s: float = Field(
        default=1.0,
        gt=0,
        le=60,
        description="A request waiting with `Prefer: wait` re-reads its job this often, as a "
        "safety net "
        "for a lost notification (the answer normally comes on the store's notification).",
    )

    # --- auth ----------------------------------------------------------------------------------
    auth_enabled: bool = Field(default=False, description="Require `Authorization: Bearer <key>`.")
    api_keys: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="sha256 hex digests of the accepted API keys (`python -m "
        "toothseg_service.auth hash-key KEY`).",
    )
    admin_api_keys: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="sha256 hex digests of admin keys: they see and manage every tenant's jobs "
        "(ops).",
    )
    open_health: bool = Field(
        default=True, description="/livez, /readyz and /metrics need no key even with auth on."
    )

    # --- retention -----------------------------------------------------------------------------
    result_ttl_s: float = Field(
        default=24 * 3600, gt=0, description="Finished jobs and their files are deleted after this."
    )
    sweep_interval_s: float = Field(default=60.0, gt=0, description="How often the sweeper runs.")

    # --- callbacks -----------------------------------------------------------------------------
    callback_allowlist: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="Hosts (host or host:port, `*.domain` wildcards) callback_url may point to. "
        "Empty = callbacks disabled.",
    )
    callback_secret: str = Field(
        default="",
        description="HMAC-SHA256 key of the X-ToothSeg-Signature header; at least "
        f"{MIN_CALLBACK_SECRET} characters whenever callbacks are enabled.",
    )
    callback_attempts: int = Field(default=5, ge=1, le=20, description="Delivery attempts.")
    callback_backoff_s: float = Field(
        default=1.0, gt=0, description="First retry delay; doubles each attempt."
    )
    callback_timeout_s: float = Field(default=10.0, gt=0, description="Per-attempt HTTP timeout.")

    # --- workers -------------------------------------------------------------------------------
    workers: int = Field(
        default=1, ge=0, le=64, description="Embedded worker processes (0 = accept jobs, run none)."
    )
    max_attempts: int = Field(
        default=3, ge=1, description="A job whose worker died this many times is failed."
    )
    worker_nice: int = Field(
        default=10,
        ge=0,
        le=19,
        description="Added to each worker process's nice value, so that the API, on the same "
        "cores, answers status polls first while the workers compute (0 = same priority).",
    )
    worker_heartbeat_s: float = Field(default=2.0, gt=0, description="Worker heartbeat period.")
    worker_dead_after_s: float = Field(
        default=10.0, gt=0, description="A worker silent this long is dead; its job is requeued."
    )
    max_jobs_per_child: int = Field(
        default=200, ge=1, description="Recycle a worker process after this many jobs."
    )
    task_soft_time_limit_s: float = Field(
        default=300, gt=0, description="Celery soft time limit (s)."
    )
    task_time_limit_s: float = Field(
        default=360, gt=0, description="Hard time limit per job (s), Celery and embedded."
    )
    visibility_timeout_s: int = Field(
        default=420, ge=1, description="Redis visibility timeout; must exceed the hard time limit."
    )
    max_memory_per_child_kb: int = Field(
        default=2_000_000, ge=1024, description="Celery max_memory_per_child (KiB)."
    )

    @field_validator("api_keys", "admin_api_keys", "callback_allowlist", mode="before")
    @classmethod
    def _lists(cls, value: Any) -> Any:
        return _split_list(value)

    @field_validator("api_keys", "admin_api_keys")
    @classmethod
    def _hex_digests(cls, value: list[str]) -> list[str]:
        out = []
        for v in value:
            v = v.strip().lower()
            if len(v) != 64 or any(c not in "0123456789abcdef" for c in v):
                raise ValueError(
                    "api_keys must be sha256 hex digests of the keys, not the keys themselves "
                    "(python -m toothseg_service.auth hash-key KEY)"
                )
            out.append(v)
        return out

    @model_validator(mode="after")
    def _consistent(self) -> ServiceSettings:
        if self.auth_enabled and not (self.api_keys or self.admin_api_keys):
            raise ValueError("auth_enabled is set but api_keys is empty")
        if self.callback_allowlist and len(self.callback_secret) < MIN_CALLBACK_SECRET:
            raise ValueError(
                f"callback_allowlist enables callbacks, so callback_secret must be at least "
                f"{MIN_CALLBACK_SECRET} characters (got {len(self.callback_secret)}); "
                "generate one with: python -c 'import secrets; print(secrets.token_urlsafe(32))'"
            )
        if self.visibility_timeout_s <= self.task_time_limit_s:
            raise ValueError("visibility_timeout_s must be greater than task_time_limit_s")
        if self.task_soft_time_limit_s >= self.task_time_limit_s:
            raise ValueError("task_soft_time_limit_s must be smaller than task_time_limit_s")
        return self

    # --- derived -------------------------------------------------------------------------------
    @property
    def embedded(self) -> bool:
        return not self.broker_url

    @property
    def resolved_store_url(self) -> str:
        if self.store_url:
            return self.store_url
        if self.broker_url and self.broker_url.startswith(("redis://", "rediss://")):
            return self.broker_url
        return f"sqlite:///{(self.data_dir / 'jobs.sqlite3').resolve()}"


@lru_cache(maxsize=1)
def get_settings() -> ServiceSettings:
    """Settings from the environment, read once per process."""
    return ServiceSettings()
