"""Prometheus metrics, one registry per app so test apps do not collide."""

from __future__ import annotations

import time
from collections.abc import Sequence

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from starlette.requests import Request
from starlette.routing import Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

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
        self.recognitions_dropped = Counter(
            "den3d_recognitions_not_stored_total",
            "Recognitions not kept for correct: write-behind queue full or the database "
            "failing (service/recognition_log.py); with serve_stale_on_db_error false those "
            "requests were answered 503",
            registry=self.registry,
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


class MetricsMiddleware:
    """Counts and times every HTTP request by route template, method and status.

    A plain ASGI middleware: Starlette's ``BaseHTTPMiddleware`` (``@app.middleware("http")``)
    runs the rest of the app in a separate task with memory streams between them, which cost
    ~1.5 ms of a 2-core machine's CPU on every recognize request.
    """

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        status = 500

        async def send_status(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, send_status)
        finally:
            request = Request(scope)
            metrics: Metrics = request.app.state.metrics
            route = route_template(request)
            method = str(scope["method"])
            metrics.requests.labels(route, method, str(status)).inc()
            metrics.latency.labels(route, method).observe(time.perf_counter() - t0)


def job_duration_stats(newest_first: Sequence[float]) -> dict[str, float]:
    """last / p50 / p90 / max of job durations in seconds (newest first); {} when none."""
    if not newest_first:
        return {}
    ordered = sorted(newest_first)

    def q(p: float) -> float:
        return ordered[min(len(ordered) - 1, round(p * (len(ordered) - 1)))]

    return {"last": newest_first[0], "p50": q(0.5), "p90": q(0.9), "max": ordered[-1]}
