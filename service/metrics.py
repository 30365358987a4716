"""Prometheus metrics, one registry per app so test apps do not collide."""

from __future__ import annotations

import time
from collections.abc import Awaitable, Callable, Sequence
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from starlette.requests import Request
from starlette.responses import Response
from starlette.routing import Match

#: How many recent succeeded learning jobs ``den3d_learning_job_seconds`` summarises.
JOB_WINDOW = 100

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
        # Set at scrape time from the jobs table (see job_duration_stats): learning runs in the
        # worker process, so a histogram observed there would never reach this registry.
        self.job_seconds = Gauge(
            "den3d_learning_job_seconds",
            "Wall time of the last attempt of recent succeeded learning jobs, from the jobs "
            f"table (last {JOB_WINDOW}): stat = last | p50 | p90 | max",
            ["stat"], registry=self.registry,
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


def job_duration_stats(newest_first: Sequence[float]) -> dict[str, float]:
    """last / p50 / p90 / max of job durations in seconds (newest first); {} when none."""
    if not newest_first:
        return {}
    ordered = sorted(newest_first)

    def q(p: float) -> float:
        return ordered[min(len(ordered) - 1, round(p * (len(ordered) - 1)))]

    return {"last": newest_first[0], "p50": q(0.5), "p90": q(0.9), "max": ordered[-1]}
