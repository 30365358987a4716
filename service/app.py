"""The FastAPI app factory: ``create_app(settings)`` builds an isolated app (tests make many)."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager, suppress
from typing import Any

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.concurrency import run_in_threadpool
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from models.backbone import Backbone, build_backbone
from service.auth import KeyRing
from service.core import Den3dService
from service.errors import document_problems, install_handlers, problem
from service.metrics import JOB_WINDOW, Metrics, MetricsMiddleware, job_duration_stats
from service.registry import HeadRegistry
from service.routers import cloud, objects, ops, ui
from service.schemas import Health, Ready
from service.settings import Settings, is_loopback
from storage import category_repository, job_repository
from storage.db import check_connection, make_engine, make_session_factory, run_migrations
from storage.errors import StorageError

log = logging.getLogger("den3d.app")
API_VERSION = "1.0.0"


class BodyLimit:
    """Refuse bodies over ``limit`` bytes with 413, by Content-Length and while streaming."""

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app = app
        self.limit = limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        length = headers.get(b"content-length")
        if length is not None and length.isdigit() and int(length) > self.limit:
            await self._reject(scope, receive, send)
            return
        seen = 0

        async def limited() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.limit:
                    raise _TooLarge
            return message

        try:
            await self.app(scope, limited, send)
        except _TooLarge:
            await self._reject(scope, receive, send)

    async def _reject(self, scope: Scope, receive: Receive, send: Send) -> None:
        request = Request(scope, receive)
        response = problem(
            413, "Payload too large", f"request body exceeds {self.limit} bytes", request
        )
        await response(scope, receive, send)


class _TooLarge(Exception):
    pass


def create_app(settings: Settings | None = None, *, backbone: Backbone | None = None) -> FastAPI:
    """Build the app; the database, backbone and head are set up in the lifespan."""
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if settings.open_access:
            log.warning(
                "den3d is running WITHOUT authentication on %s (no DEN3D_API_KEYS)", settings.host
            )
        engine = make_engine(settings.database_url)
        await run_in_threadpool(run_migrations, engine)
        sessions = make_session_factory(engine)
        bb = backbone if backbone is not None else await run_in_threadpool(
            lambda: build_backbone(
                settings.backbone,
                image_size=settings.image_size,
                num_threads=settings.torch_threads,
                runtime=settings.backbone_runtime,
            )
        )
        registry = HeadRegistry(
            sessions,
            feature_identity=bb.identity,
            feature_dim=bb.feature_dim,
            poll_s=settings.version_poll_s,
        )
        await run_in_threadpool(registry.refresh)
        registry.start()
        app.state.engine = engine
        app.state.service = Den3dService(settings, bb, sessions, registry)
        app.state.service.recognition_log.on_drop = app.state.metrics.recognitions_dropped.inc
        try:
            yield
        finally:
            app.state.service.close()
            registry.stop()
            engine.dispose()

    app = FastAPI(
        title="den3d",
        version=API_VERSION,
        description=(
            "Open-ended 3D object recognition: recognize objects from three views, teach new "
            "categories while running (3D_DEN: a dynamically expandable network head on frozen "
            "ImageNet features). Errors are RFC 9457 problem details."
        ),
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.keyring = KeyRing(settings)
    app.state.metrics = Metrics()
    install_handlers(app)
    document_problems(app)
    objects.document_json_bodies(app)
    app.add_middleware(MetricsMiddleware)
    app.add_middleware(BodyLimit, limit=settings.max_body_bytes)
    app.include_router(objects.router)
    app.include_router(ops.router)
    app.include_router(cloud.router)
    app.include_router(ui.router)

    @app.get("/healthz", operation_id="healthz", response_model=Health, tags=["health"])
    async def healthz() -> Health:
        """The process is alive."""
        return Health(status="ok")

    @app.get(
        "/readyz",
        operation_id="readyz",
        response_model=Ready,
        tags=["health"],
        responses={503: {"model": Ready, "description": "not ready"}},
    )
    async def readyz(request: Request) -> Any:
        """Database reachable, backbone and an active head loaded."""
        service: Den3dService = request.app.state.service
        db_ok = True
        detail = None
        try:
            await run_in_threadpool(check_connection, request.app.state.engine)
        except StorageError as exc:
            # Unauthenticated endpoint: say what is wrong, not where the database lives.
            db_ok, detail = False, "database unavailable (the server log says why)"
            log.debug("readyz: %s", exc)
        loaded = service.registry.current
        if loaded is None and detail is None:
            detail = "no active model yet: " + service.not_ready_message()
        ok = db_ok and loaded is not None
        body = Ready(
            status="ready" if ok else "not ready",
            database=db_ok,
            backbone=service.backbone.identity,
            active_version=loaded.version if loaded else None,
            detail=detail,
        )
        return JSONResponse(body.model_dump(mode="json"), status_code=200 if ok else 503)

    @app.get("/metrics", operation_id="metrics", tags=["health"], response_class=Response)
    async def metrics(request: Request) -> Response:
        """Prometheus metrics."""
        m: Metrics = request.app.state.metrics
        service: Den3dService = request.app.state.service
        loaded = service.registry.current
        m.active_version.set(loaded.version if loaded else 0)
        m.categories.set(loaded.head.num_categories if loaded else 0)

        def db_gauges() -> None:
            with service.sessions() as session:
                cats = category_repository.list_with_counts(session)
                m.rehearsal_size.set(sum(c.example_count for c in cats))
                counts: dict[str, int] = {}
                durations: list[float] = []  # newest first
                for job in job_repository.list_jobs(session, 1000, None):
                    counts[job.status] = counts.get(job.status, 0) + 1
                    if (
                        job.status == "succeeded" and job.kind == "learn"
                        and job.started_at and job.finished_at and len(durations) < JOB_WINDOW
                    ):
                        durations.append((job.finished_at - job.started_at).total_seconds())
                for status in ("queued", "running", "succeeded", "failed"):
                    m.jobs.labels(status).set(counts.get(status, 0))
                for stat, seconds in job_duration_stats(durations).items():
                    m.job_seconds.labels(stat).set(seconds)

        with suppress(StorageError):
            await run_in_threadpool(db_gauges)
        return Response(generate_latest(m.registry), media_type=CONTENT_TYPE_LATEST)

    return app


def check_bind(settings: Settings) -> None:
    """Refuse an open service on a non-loopback address (Settings validates it too)."""
    if settings.open_access and not is_loopback(settings.host):
        raise SystemExit(f"refusing to serve without API keys on {settings.host}")
