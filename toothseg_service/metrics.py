"""Prometheus metrics.  Job counts, queue depth, stage durations and live workers are read
from the job store at scrape time, so they are right whichever process did the work;
upload bytes and HTTP requests are counted in the API process."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Histogram
from prometheus_client.core import (
    GaugeMetricFamily,
    HistogramMetricFamily,
)
from prometheus_client.registry import Collector

from toothseg_jobs.store import STATES, JobStore


class StoreCollector(Collector):
    def __init__(self, store: JobStore) -> None:
        self.store = store

    def collect(self) -> Iterator[Any]:
        counts = self.store.counts()
        g = GaugeMetricFamily("toothseg_jobs", "Jobs in the store by state.", labels=["state"])
        for s in STATES:
            g.add_metric([s], counts.get(s, 0))
        yield g
        yield GaugeMetricFamily(
            "toothseg_queue_depth", "Jobs waiting for a worker.", value=counts.get("queued", 0)
        )
        workers = self.store.workers()
        yield GaugeMetricFamily(
            "toothseg_workers_alive", "Workers with a live heartbeat.", value=len(workers)
        )
        h = HistogramMetricFamily(
            "toothseg_stage_duration_seconds",
            "Pipeline stage durations of succeeded jobs.",
            labels=["stage"],
        )
        for stage, st in sorted(self.store.stage_stats().items()):
            buckets = [(le, float(n)) for le, n in st["buckets"].items()]
            h.add_metric([stage], buckets, sum_value=st["sum"])
        yield h


class ServiceMetrics:
    def __init__(self, store: JobStore) -> None:
        self.registry = CollectorRegistry(auto_describe=False)
        self.registry.register(StoreCollector(store))
        self.upload_bytes = Counter(
            "toothseg_upload_bytes", "Bytes of scan files received.", registry=self.registry
        )
        self.uploads = Counter(
            "toothseg_uploads", "Upload outcomes.", ["outcome"], registry=self.registry
        )
        self.requests = Counter(
            "toothseg_http_requests",
            "HTTP requests by route and status.",
            ["method", "route", "status"],
            registry=self.registry,
        )
        self.latency = Histogram(
            "toothseg_http_request_duration_seconds",
            "HTTP request latency by route.",
            ["route"],
            buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 10.0),
            registry=self.registry,
        )
