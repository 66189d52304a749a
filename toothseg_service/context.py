"""The per-app runtime objects (settings, store, storage, dispatcher, metrics)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from fastapi import Request

from toothseg_jobs.settings import ServiceSettings
from toothseg_jobs.storage import Storage
from toothseg_jobs.store import JobStore
from toothseg_service.dispatch import Dispatcher
from toothseg_service.metrics import ServiceMetrics


@dataclass
class ServiceContext:
    settings: ServiceSettings
    store: JobStore
    storage: Storage
    dispatcher: Dispatcher
    metrics: ServiceMetrics
    extra: dict[str, Any] = field(default_factory=dict)


def get_ctx(request: Request) -> ServiceContext:
    return request.app.state.ctx  # type: ignore[no-any-return]
