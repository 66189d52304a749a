"""The per-app runtime objects (settings, store, storage, dispatcher, metrics)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from fastapi import Request

from service.dispatch import Dispatcher
from service.metrics import ServiceMetrics
from service.settings import ServiceSettings
from service.storage import Storage
from service.store import JobStore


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
