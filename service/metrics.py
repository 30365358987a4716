"""Prometheus metrics, one registry per app so test apps do not collide."""

from __future__ import annotations

import time
from collections.abc import Awaitable, Callable
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from starlette.requests import Request
from starlette.responses import Response
from starlette.routing import Match

LATENCY_BUCKETS = (0.005, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "den3d_http_requests_total", "HTTP requests", ["route", "method", "status"],
            registry=self.registry,
        )
        self.latency = Histogram(
            "den3d_http_request_seconds", "HTTP request latency", ["route", "method"],
            buckets=LATENCY_BUCKETS, registry=self.registry,
        )
        self.active_version = Gauge(
            "den3d_active_model_version", "Model version this process serves",
            registry=self.registry,
        )
        self.categories = Gauge(
            "den3d_categories", "Categories in the served head", registry=self.registry
        )
        self.rehearsal_size = Gauge(
            "den3d_rehearsal_examples", "Stored examples (rehearsal store size)",
            registry=self.registry,
        )
        self.job_seconds = Histogram(
            "den3d_learning_job_seconds", "Duration of finished learning jobs",
            buckets=(0.5, 1, 2, 3, 5, 10, 30, 60, 120, 300), registry=self.registry,
        )
        self.jobs = Gauge(
            "den3d_learning_jobs", "Learning jobs by status", ["status"], registry=self.registry
        )


def route_template(request: Request) -> str:
    """The matched route's path template, so ids do not explode label cardinality."""
    matched = request.scope.get("route")
    if matched is not None and hasattr(matched, "path"):
        return str(matched.path)
    for route in request.app.router.routes:
        match, _ = route.matches(request.scope)
        if match == Match.FULL:
            return str(getattr(route, "path", request.url.path))
    return "unmatched"


async def metrics_middleware(
    request: Request, call_next: Callable[[Request], Awaitable[Response]]
) -> Any:
    metrics: Metrics = request.app.state.metrics
    t0 = time.perf_counter()
    status = 500
    try:
        response = await call_next(request)
        status = response.status_code
        return response
    finally:
        route = route_template(request)
        metrics.requests.labels(route, request.method, str(status)).inc()
        metrics.latency.labels(route, request.method).observe(time.perf_counter() - t0)
