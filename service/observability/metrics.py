"""Prometheus metrics, one registry per app so test apps do not collide."""

from __future__ import annotations

import time

from prometheus_client import (
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    PlatformCollector,
    ProcessCollector,
)
from starlette.requests import Request
from starlette.routing import Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

LATENCY_BUCKETS = (0.005, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)

#: Learning jobs take ~1-3 s with the fast preset on 2 cores and minutes with the paper one.
JOB_BUCKETS = (0.5, 1.0, 2.0, 3.0, 5.0, 10.0, 20.0, 30.0, 60.0, 120.0, 300.0, 600.0, 1800.0)


class Metrics:
    """The app's registry. The database-derived series (workers, jobs, rehearsal size) come
    from :class:`service.learning.learning_monitor.LearningCollector`, registered in the
    lifespan."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        # process_* (CPU, memory, fds, start time) and python_info, as the default registry has.
        ProcessCollector(registry=self.registry)
        PlatformCollector(registry=self.registry)
        self.requests = Counter(
            "den3d_http_requests_total",
            "HTTP requests",
            ["route", "method", "status"],
            registry=self.registry,
        )
        self.latency = Histogram(
            "den3d_http_request_seconds",
            "HTTP request latency",
            ["route", "method"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.active_version = Gauge(
            "den3d_active_model_version",
            "Model version this process serves",
            registry=self.registry,
        )
        self.categories = Gauge(
            "den3d_categories", "Categories in the served head", registry=self.registry
        )
        # Observed by the learning monitor for each newly finished job in the jobs table:
        # learning runs in worker processes, which export nothing themselves. Fleet-wide, so
        # every replica reports the same counts (aggregate with max, not sum).
        self.job_seconds = Histogram(
            "den3d_learning_job_seconds",
            "Wall time of the last attempt of succeeded learn jobs (all workers, from the jobs "
            "table; the same on every API replica)",
            buckets=JOB_BUCKETS,
            registry=self.registry,
        )
        self.learning_refresh_errors = Counter(
            "den3d_learning_stats_refresh_errors_total",
            "Failed reads of the learning-side numbers (database unavailable)",
            registry=self.registry,
        )
        self.recognitions = Counter(
            "den3d_recognitions_total",
            "Recognitions answered, by whether the object was known (known=false: the service "
            "asked to be taught)",
            ["known"],
            registry=self.registry,
        )
        self.recognitions_refused = Counter(
            "den3d_recognize_refused_total",
            "Recognize requests answered 503 at once because DEN3D_RECOGNIZE_MAX_IN_FLIGHT "
            "recognitions were already in flight (load shed, service/security/admission.py)",
            registry=self.registry,
        )
        self.rate_limited = Counter(
            "den3d_rate_limited_total",
            "Requests answered 429 because their API key was over DEN3D_RATE_LIMIT_PER_KEY "
            "(service/security/rate_limit.py)",
            registry=self.registry,
        )
        self.recognitions_dropped = Counter(
            "den3d_recognitions_not_stored_total",
            "Recognitions not kept for correct: write-behind queue full or the database "
            "failing (service/runtime/recognition_log.py); with serve_stale_on_db_error false "
            "those requests were answered 503",
            registry=self.registry,
        )


#: The methods counted by name; any other method is counted as ``other``. Every label of
#: the request series comes from a closed set (route templates, these, status codes), so
#: no request can add a series: with h11, a method is any token of up to 32 KB.
METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})
OTHER = "other"


def method_label(method: str) -> str:
    return method if method in METHODS else OTHER


def status_label(status: int) -> str:
    return str(status) if 100 <= status <= 599 else OTHER


def route_template(request: Request) -> str:
    """The matched route's path template, so ids do not explode label cardinality; a path
    no route matches is ``unmatched``."""
    matched = request.scope.get("route")
    if matched is not None and isinstance(getattr(matched, "path", None), str):
        return str(matched.path)
    for route in request.app.router.routes:
        match, _ = route.matches(request.scope)
        path = getattr(route, "path", None)
        if match == Match.FULL and isinstance(path, str):
            return path
    return "unmatched"


class MetricsMiddleware:
    """Counts and times every HTTP request by route template, method and status.

    A plain ASGI middleware: Starlette's ``BaseHTTPMiddleware`` (``@app.middleware("http")``)
    runs the rest of the app in a separate task with memory streams between them, which costs
    CPU on every recognize request.
    """

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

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
            metrics = self.metrics
            route = route_template(request)
            method = method_label(str(scope["method"]))
            metrics.requests.labels(route, method, status_label(status)).inc()
            metrics.latency.labels(route, method).observe(time.perf_counter() - t0)
