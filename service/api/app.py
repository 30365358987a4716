"""The FastAPI app factory: ``create_app(settings)`` builds an isolated app (tests make many)."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager

from fastapi import FastAPI
from starlette.concurrency import run_in_threadpool

from models.backbone import Backbone
from service import __version__, bootstrap
from service.api.problems import document_problems, install_handlers
from service.api.routers import (
    categories,
    changes,
    common,
    docs,
    examples,
    health,
    jobs,
    recognitions,
    ui,
    versions,
)
from service.api.routers.health import ConnectivityCheck, MetricsPage
from service.learning.learning_monitor import LearningMonitor
from service.learning.supervisor import current_supervisor
from service.observability import logs, tracing
from service.observability.metrics import Metrics, MetricsMiddleware
from service.observability.request_id import RequestIdMiddleware
from service.runtime.catalog import Catalog
from service.runtime.core import Den3dService
from service.runtime.pipelines import ServingPipelines
from service.runtime.registry import HeadRegistry
from service.security.auth import KeyRing
from service.security.guards import BodyLimit, LoopbackGuard, SecurityHeaders
from service.settings import Settings
from storage import job_repository

log = logging.getLogger("den3d.app")
API_VERSION = __version__  # the package's: /openapi.json and `den3d --version` agree


def create_app(settings: Settings | None = None, *, backbone: Backbone | None = None) -> FastAPI:
    """Build the app; the database, backbone and head are set up in the lifespan."""
    settings = settings or Settings()
    logs.install()  # paths and headers reach log lines: escape control characters

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if settings.open_access:
            log.warning(
                "den3d is running WITHOUT authentication on %s (no DEN3D_API_KEYS)", settings.host
            )
        stop = await _start(app, settings, backbone)
        try:
            yield
        finally:
            stop()

    app = FastAPI(
        title="den3d",
        version=API_VERSION,
        description=(
            "Open-ended 3D object recognition: recognize objects from three views, teach new "
            "categories while running (3D_DEN: a dynamically expandable network head on frozen "
            "ImageNet features). Errors are RFC 9457 problem details."
        ),
        lifespan=lifespan,
        docs_url=None,  # service/api/routers/docs.py serves /docs without a CDN
        redoc_url=None,
    )
    app.state.settings = settings
    app.state.keyring = KeyRing(settings)
    app.state.tracing = tracing.configure(settings, "api")
    app.state.metrics = Metrics()
    install_handlers(app)
    document_problems(app)
    common.document_json_bodies(app)
    app.add_middleware(MetricsMiddleware)
    app.add_middleware(BodyLimit, limit=settings.max_body_bytes)
    if settings.open_access:
        app.add_middleware(LoopbackGuard)  # before any other work
    app.add_middleware(SecurityHeaders)  # every answer, the guards' refusals included
    app.add_middleware(RequestIdMiddleware)  # outermost: every answer carries the id
    for resource in (recognitions, examples, categories, versions, jobs, changes):
        app.include_router(resource.router)
    app.include_router(ui.router)
    app.include_router(docs.router)  # /docs, /docs/assets

    app.include_router(health.router)  # /healthz, /readyz, /metrics
    app.state.tracing.instrument_app(app)  # outermost: the span covers every guard

    return app


async def _start(app: FastAPI, settings: Settings, backbone: Backbone | None) -> Callable[[], None]:
    """The lifespan's start: database (bootstrap), backbone, head registry, runtime, learning
    monitor, in ``app.state``. Returns what stops them again, in reverse order."""
    database = await run_in_threadpool(bootstrap.open_database, settings)
    app.state.tracing.instrument_engine(database.engine)
    sessions = database.sessions
    bb = (
        backbone
        if backbone is not None
        else await run_in_threadpool(bootstrap.build_backbone, settings)
    )
    # An active version of another feature pipeline (an upgrade) is served with its own.
    pipelines = ServingPipelines(settings, bb)
    registry = HeadRegistry(
        sessions,
        feature_identity=bb.identity,
        feature_dim=bb.feature_dim,
        poll_s=settings.version_poll_s,
        pipelines=pipelines,
    )
    await run_in_threadpool(registry.refresh)
    registry.start()
    metrics: Metrics = app.state.metrics
    catalog = Catalog(sessions, database.engine)
    service = Den3dService(settings, bb, sessions, registry, catalog=catalog, pipelines=pipelines)
    supervisor = current_supervisor()  # den3d serve's own worker, woken on every queued job
    if supervisor is not None:
        job_repository.on_job_queued(sessions, supervisor.wake)
    service.recognition_log.on_drop = metrics.recognitions_dropped.inc
    service.admission.on_refuse.append(metrics.recognitions_refused.inc)
    service.answers.on_answer = lambda known: metrics.recognitions.labels(
        "true" if known else "false"
    ).inc()
    app.state.database = database
    app.state.service = service
    # /metrics and /readyz read the learning side from this cache, never the database.
    monitor = LearningMonitor(
        Catalog(database.read_only_sessions()),
        metrics,
        interval_s=settings.learning_refresh_s,
        stale_after_s=settings.worker_stale_s,
    )
    metrics.registry.register(monitor.collector)
    await run_in_threadpool(monitor.refresh)
    monitor.start()
    app.state.learning_monitor = monitor
    app.state.db_check = ConnectivityCheck(catalog.check_connection)
    app.state.metrics_page = MetricsPage(metrics)
    monitor.on_refresh = app.state.metrics_page.invalidate

    def stop() -> None:
        monitor.stop()
        metrics.registry.unregister(monitor.collector)
        service.close()
        registry.stop()
        database.dispose()
        app.state.tracing.shutdown()

    return stop
