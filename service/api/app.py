"""The FastAPI app factory: ``create_app(settings)`` builds an isolated app (tests make many):
its typed state (:mod:`service.api.state`), error handlers, middleware and routers."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI

from models.backbone import Backbone
from service import __version__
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
from service.api.state import AppState, start
from service.observability import logs, tracing
from service.observability.metrics import Metrics, MetricsMiddleware
from service.observability.request_id import RequestIdMiddleware
from service.security.auth import KeyRing
from service.security.guards import BodyLimit, LoopbackGuard, SecurityHeaders
from service.settings import Settings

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
        running = await start(state, backbone)
        state.running = running
        try:
            yield
        finally:
            state.running = None
            running.stop()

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
    metrics = Metrics()
    state = AppState(
        settings=settings,
        keyring=KeyRing(settings, on_rate_limited=metrics.rate_limited.inc),
        tracing=tracing.configure(settings, "api"),
        metrics=metrics,
    )
    app.state.den3d = state
    install_handlers(app)
    document_problems(app)
    common.document_json_bodies(app)
    app.add_middleware(MetricsMiddleware, metrics=state.metrics)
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
    state.tracing.instrument_app(app)  # outermost: the span covers every guard

    return app
