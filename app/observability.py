"""Prometheus metrics (prefix ``bcserve_``, base units, no id labels).

HTTP requests and latency by route template (a plain ASGI middleware); predictions by
policy and version (``/v1/predict`` and the OIP's infer); loaded policies; build info;
free bytes per volume and corrupted artifacts (``StorageCollector``); and the job
metrics that ``app.job_metrics`` reads from the database at scrape time.

With several API processes (``bcserve api --processes N``) the counters and histograms go
through prometheus_client's multiprocess files (``PROMETHEUS_MULTIPROC_DIR``, set by the
CLI), so a scrape of any one process reports the sum over all of them; so does the policy
cache gauge (``livesum``: the live processes' caches).
"""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Iterator
from typing import Any

import torch
from fastapi import FastAPI, Response
from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
)
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from prometheus_client.multiprocess import MultiProcessCollector, mark_process_dead
from prometheus_client.registry import Collector
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.job_metrics import JobsCollector
from app.storage import CORRUPTIONS

PREDICT_BUCKETS = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5)


def route_template(scope: Scope) -> str:
    """The matched route's full path template (``/v1/jobs/{job_id}``), or ``unmatched``."""
    context = scope.get("fastapi", {}).get("effective_route_context")  # nested routers
    return str(getattr(context, "path", None) or getattr(scope.get("route"), "path", "unmatched"))


class MetricsMiddleware:
    def __init__(self, app: ASGIApp, requests: Counter, latency: Histogram) -> None:
        self.app, self.requests, self.latency = app, requests, latency
        self._children: dict[tuple[str, str, int], tuple[Any, Any]] = {}
        """Labelled (latency, requests) children by (method, route template, status)."""

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = [500]

        async def send_and_record(message: Message) -> None:
            if message["type"] == "http.response.start":
                status[0] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_and_record)
        finally:
            key = (scope["method"], route_template(scope), status[0])
            children = self._children.get(key)
            if children is None:  # the label sets the metrics keep children for anyway
                children = self._children[key] = (
                    self.latency.labels(key[0], key[1]), self.requests.labels(key[0], key[1], str(key[2]))
                )
            children[0].observe(time.perf_counter() - start)
            children[1].inc()


class PredictMetrics:
    """Predictions by policy and version, and predict latency by policy.

    The hot path pays two dict lookups and three increments: the labelled children are
    cached per (policy, version). Only resolved versions are recorded, so a client cannot
    mint label values by asking for policies that do not exist.
    """

    def __init__(self, registry: CollectorRegistry) -> None:
        self.requests = Counter(
            "bcserve_predictions", "Predict calls answered", ["policy", "version"], registry=registry
        )
        self.rows = Counter(
            "bcserve_predicted_observations", "Observations answered by predict calls",
            ["policy", "version"], registry=registry,
        )
        self.latency = Histogram(
            "bcserve_predict_duration_seconds", "Predict latency inside the API (parse to answer)",
            ["policy"], buckets=PREDICT_BUCKETS, registry=registry,
        )
        self._children: dict[tuple[str, int], tuple[Any, Any, Any]] = {}

    def record(self, policy: str, version: int, rows: int, seconds: float) -> None:
        children = self._children.get((policy, version))
        if children is None:
            children = (
                self.requests.labels(policy, str(version)),
                self.rows.labels(policy, str(version)),
                self.latency.labels(policy),
            )
            self._children[(policy, version)] = children
        children[0].inc()
        children[1].inc(rows)
        children[2].observe(seconds)


class ProcessCollector(Collector):
    """Build info, computed at scrape time."""

    def __init__(self, app: FastAPI) -> None:
        self.app = app
        self.build = {"version": app.version, "python": platform.python_version(), "torch": torch.__version__}

    def collect(self) -> Iterator[GaugeMetricFamily]:
        info = GaugeMetricFamily("bcserve_build_info", "Versions of bcserve and its main components",
                                 labels=list(self.build))
        info.add_metric(list(self.build.values()), 1)
        yield info


class StorageCollector(Collector):
    """Free bytes on each volume bcserve writes to, and corrupted artifacts, at scrape time.

    ``bcserve_artifacts_corrupted_total`` counts what this process found; the quarantined
    count is the store's (every process's finds, until an operator clears them)."""

    def __init__(self, app: FastAPI) -> None:
        self.app = app

    def collect(self) -> Iterator[GaugeMetricFamily | CounterMetricFamily]:
        state = self.app.state
        free = GaugeMetricFamily(
            "bcserve_volume_free_bytes", "Bytes free on each volume bcserve writes to",
            labels=["volume", "mount"],
        )
        for volume in state.volumes:
            try:
                free.add_metric([volume.name, str(volume.mount)], volume.free_bytes())
            except OSError:  # unmounted meanwhile: left out of this scrape
                continue
        yield free
        floor = GaugeMetricFamily("bcserve_volume_min_free_bytes", "BCSERVE_MIN_FREE_MB, in bytes")
        floor.add_metric([], state.settings.min_free_mb * 2**20)
        yield floor
        corrupted = CounterMetricFamily(
            "bcserve_artifacts_corrupted", "Artifacts found not to match their sha256 (this process)"
        )
        corrupted.add_metric([], CORRUPTIONS["detected"])
        yield corrupted
        try:
            quarantined = len(state.store.quarantined())
        except Exception:  # the store is away: /readyz says so
            return
        gauge = GaugeMetricFamily("bcserve_artifacts_quarantined", "Artifacts moved aside as corrupted")
        gauge.add_metric([], quarantined)
        yield gauge


def cache_gauge(registry: CollectorRegistry) -> Gauge:
    """Policies loaded in the policy caches, set by each cache when it changes.

    With several API processes the value is each live process's, summed (``livesum``): a
    process that stops cleanly takes its value away (``mark_dead``), a SIGKILLed one's
    value stays until the next ``bcserve api`` start clears the folder."""
    return Gauge(
        "bcserve_policy_cache_policies",
        "Policies loaded in the API's policy caches (summed over the live API processes)",
        multiprocess_mode="livesum", registry=registry,
    )


def mark_dead() -> None:
    """This API process is stopping: its live gauges leave the multiprocess sums."""
    if os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
        mark_process_dead(os.getpid())


def install_metrics(app: FastAPI) -> None:
    registry = CollectorRegistry()
    requests = Counter(
        "bcserve_http_requests_total", "HTTP requests", ["method", "route", "status"],
        registry=registry,
    )
    latency = Histogram(
        "bcserve_http_request_duration_seconds", "HTTP request latency", ["method", "route"],
        buckets=(0.0005, 0.001, 0.002, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10),
        registry=registry,
    )
    app.state.metrics_registry = registry
    app.state.predict_metrics = PredictMetrics(registry)
    cached = cache_gauge(registry)
    cached.set(len(app.state.policy_cache))
    app.state.policy_cache.observer = cached.set
    scraped = registry
    if os.environ.get("PROMETHEUS_MULTIPROC_DIR"):  # every process's values, summed from the files
        scraped = CollectorRegistry()
        MultiProcessCollector(scraped)
    scraped.register(ProcessCollector(app))
    scraped.register(StorageCollector(app))
    scraped.register(JobsCollector(lambda: app.state.connect()))
    app.add_middleware(MetricsMiddleware, requests=requests, latency=latency)

    @app.get("/metrics", include_in_schema=False)
    def metrics() -> Response:
        return Response(generate_latest(scraped), media_type=CONTENT_TYPE_LATEST)
