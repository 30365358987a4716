"""The API process's state, typed: what :func:`service.api.app.create_app` builds at once
(settings, keys, tracing, metrics) and what its lifespan starts (:func:`start`, the process's
composition root: database, backbone, head registry, runtime, learning monitor, probes).

Routers never read ``request.app.state`` themselves: :mod:`service.api.deps` hands them each
part through an ``Annotated`` dependency.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from fastapi import FastAPI
from starlette.concurrency import run_in_threadpool

from models.backbone import Backbone
from service import bootstrap
from service.api.probes import ConnectivityCheck, MetricsPage
from service.errors import NotReadyError
from service.learning.learning_monitor import LearningMonitor
from service.learning.supervisor import current_supervisor
from service.observability.metrics import Metrics
from service.observability.tracing import Tracing
from service.runtime.catalog import Catalog
from service.runtime.core import Den3dService
from service.runtime.pipelines import ServingPipelines
from service.runtime.registry import HeadRegistry
from service.security.auth import KeyRing
from service.settings import Settings


@dataclass(frozen=True)
class Running:
    """What the lifespan started; gone again when it ends."""

    database: bootstrap.Database
    service: Den3dService
    learning_monitor: LearningMonitor
    """The learning side of ``/metrics`` and ``/readyz``, read from a cache, never the
    database."""
    db_check: ConnectivityCheck
    metrics_page: MetricsPage
    stop: Callable[[], None]
    """Stops the above in reverse order."""


@dataclass
class AppState:
    """One app's state (``app.state.den3d``); ``running`` is set while its lifespan runs."""

    settings: Settings
    keyring: KeyRing
    tracing: Tracing
    metrics: Metrics
    running: Running | None = None

    @property
    def live(self) -> Running:
        """The started parts; 503 before the lifespan started them or after it stopped."""
        if self.running is None:
            raise NotReadyError("the service is starting or stopping; retry shortly")
        return self.running


def app_state(app: FastAPI) -> AppState:
    """The :class:`AppState` that ``create_app`` put on ``app``."""
    state: AppState = app.state.den3d
    return state


async def start(state: AppState, backbone: Backbone | None) -> Running:
    """The lifespan's start, in dependency order: the database (migrated), the backbone, the
    head registry, the runtime with its collaborators and the metrics hooks, the learning
    monitor and the probes."""
    settings, metrics = state.settings, state.metrics
    database = await run_in_threadpool(bootstrap.open_database, settings)
    state.tracing.instrument_engine(database.engine)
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
    catalog = Catalog(sessions, database.engine)
    service = bootstrap.build_service(
        settings,
        bb,
        sessions,
        registry,
        catalog=catalog,
        pipelines=pipelines,
        hooks=bootstrap.RuntimeHooks(
            recognition_dropped=metrics.recognitions_dropped.inc,
            recognition_refused=metrics.recognitions_refused.inc,
            answered=lambda known: metrics.recognitions.labels("true" if known else "false").inc(),
        ),
    )
    supervisor = current_supervisor()  # den3d serve's own worker, woken on every queued job
    if supervisor is not None:
        bootstrap.wake_on_queued_jobs(database, supervisor.wake)
    page = MetricsPage(metrics)
    monitor = LearningMonitor(
        Catalog(database.read_only_sessions()),
        metrics,
        interval_s=settings.learning_refresh_s,
        stale_after_s=settings.worker_stale_s,
        on_refresh=page.invalidate,
    )
    metrics.registry.register(monitor.collector)
    await run_in_threadpool(monitor.refresh)
    monitor.start()

    def stop() -> None:
        monitor.stop()
        metrics.registry.unregister(monitor.collector)
        service.close()
        registry.stop()
        database.dispose()
        state.tracing.shutdown()

    return Running(
        database=database,
        service=service,
        learning_monitor=monitor,
        db_check=ConnectivityCheck(catalog.check_connection),
        metrics_page=page,
        stop=stop,
    )
