"""``/healthz``, ``/readyz``, ``/metrics``: probes and scrapers, no key (see the security review).

None of them may cost the serving path anything measurable, however often they are called:
``/metrics`` renders the app's registry, whose database-derived series are cached
by :class:`service.learning.learning_monitor.LearningMonitor`; ``/readyz`` reads the same cache for
its
``learning`` field, and its database round trip is shared: at most one is in flight per process
and its answer is reused for :data:`DB_CHECK_REUSE_S`. Nothing here waits on the thread pool
that recognize and teach use, except that one shared connectivity check and, only while an
upgrade moves the stored examples to a new feature pipeline, its cached status (``upgrade``).

Readiness (HTTP 200 vs 503) is the database, the backbone and an active head: what recognize
needs. The learning side (workers alive, queued jobs, a supervisor that gave up) is reported in
``learning`` but never fails readiness, in the single-process or the fleet case: taking a
replica out of the load balancer because no worker runs would stop recognize as well and
cure nothing, since no API replica can start a worker elsewhere. Alert on
``learning.status == "degraded"`` or on ``den3d_learning_workers_alive == 0`` instead.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import time
from collections.abc import Callable
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.concurrency import run_in_threadpool

from service.api.schemas import Health, Learning, Ready, Upgrade
from service.errors import Unavailable
from service.learning.learning_monitor import LearningHealth, LearningMonitor
from service.observability.metrics import Metrics
from service.runtime.core import Den3dService

log = logging.getLogger("den3d.app")

router = APIRouter(tags=["health"])

#: How long one database connectivity answer serves every ``/readyz`` that asks.
DB_CHECK_REUSE_S = 1.0

#: How long one rendering of the registry serves every ``/metrics`` that asks. A render costs
#: ~3 ms of event-loop CPU (process_* reads /proc); scrapers poll every 5-60 s, so reuse within
#: a second is invisible to them and caps what looping scrapers can take from recognize.
METRICS_REUSE_S = 1.0


class MetricsPage:
    """The rendered registry, reused for :data:`METRICS_REUSE_S` (or until :meth:`invalidate`)."""

    def __init__(self, metrics: Metrics, reuse_s: float = METRICS_REUSE_S) -> None:
        self._metrics = metrics
        self._reuse_s = reuse_s
        self._at = float("-inf")
        self._body = b""

    def invalidate(self) -> None:
        """Render afresh on the next scrape (new learning numbers were read)."""
        self._at = float("-inf")

    def body(self, service: Den3dService) -> bytes:
        now = time.monotonic()
        if now - self._at >= self._reuse_s:
            loaded = service.registry.current
            self._metrics.active_version.set(loaded.version if loaded else 0)
            self._metrics.categories.set(loaded.head.num_categories if loaded else 0)
            self._body, self._at = generate_latest(self._metrics.registry), now
        return self._body


class ConnectivityCheck:
    """``SELECT 1`` shared by concurrent probes: one in flight, its answer reused ~1 s.

    ``check`` is the catalog's round trip
    (:meth:`service.runtime.catalog.Catalog.check_connection`).
    """

    def __init__(self, check: Callable[[], None], reuse_s: float = DB_CHECK_REUSE_S) -> None:
        self._check = check
        self._reuse_s = reuse_s
        self._lock = asyncio.Lock()
        self._at = float("-inf")
        self._ok = False
        self.checks = 0  # round trips actually made (tests)

    async def ok(self) -> bool:
        if time.monotonic() - self._at < self._reuse_s:
            return self._ok
        async with self._lock:  # the others wait here as coroutines, not as pool threads
            if time.monotonic() - self._at < self._reuse_s:
                return self._ok
            self.checks += 1
            try:
                await run_in_threadpool(self._check)
                self._ok = True
            except Unavailable as exc:
                self._ok = False
                log.debug("readyz: %s", exc)
            self._at = time.monotonic()
            return self._ok


def learning_body(health: LearningHealth) -> Learning:
    snap, sup = health.snapshot, health.supervisor
    return Learning(
        status=health.status,
        workers_alive=snap.workers_alive if snap else None,
        workers_busy=snap.workers_busy if snap else None,
        jobs_queued=snap.jobs_queued if snap else None,
        oldest_queued_job_age_s=snap.oldest_queued_age_s() if snap else None,
        supervisor=sup.state.value if sup else None,
        worker_restarts=sup.restarts if sup else None,
        detail=health.detail,
        read_age_s=snap.read_age_s() if snap else None,
    )


def upgrade_body(service: Den3dService) -> Upgrade | None:
    status = service.upgrade()
    return None if status is None else Upgrade(**dataclasses.asdict(status))


@router.get("/healthz", operation_id="healthz", response_model=Health)
async def healthz() -> Health:
    """The process is alive."""
    return Health(status="ok")


@router.get(
    "/readyz",
    operation_id="readyz",
    response_model=Ready,
    responses={503: {"model": Ready, "description": "not ready"}},
)
async def readyz(request: Request) -> Any:
    """Database reachable, backbone and an active head loaded; ``learning`` reports workers
    and queued jobs without affecting readiness (degraded learning still answers 200)."""
    service: Den3dService = request.app.state.service
    check: ConnectivityCheck = request.app.state.db_check
    monitor: LearningMonitor = request.app.state.learning_monitor
    db_ok = await check.ok()
    # Unauthenticated endpoint: say what is wrong, not where the database lives.
    detail = None if db_ok else "database unavailable (the server log says why)"
    loaded = service.registry.current
    if loaded is None and detail is None:
        detail = "no active model yet: " + service.not_ready_message()
    ok = db_ok and loaded is not None
    # Only while the active version reads another feature pipeline (an upgrade): its status is
    # read from the database at most every learning_refresh_s.
    upgrade = None
    if loaded is not None and loaded.pipeline is not None:
        upgrade = await run_in_threadpool(upgrade_body, service)
    body = Ready(
        status="ready" if ok else "not ready",
        database=db_ok,
        backbone=service.backbone.identity,
        active_version=loaded.version if loaded else None,
        detail=detail,
        learning=learning_body(monitor.health()),
        upgrade=upgrade,
        recent_recognitions=service.answers.unknown_rate()[0],
        recent_unknown_rate=service.answers.unknown_rate()[1],
    )
    return JSONResponse(body.model_dump(mode="json"), status_code=200 if ok else 503)


@router.get("/metrics", operation_id="metrics", response_class=Response)
async def metrics(request: Request) -> Response:
    """Prometheus metrics (rendered from memory at most once a second; database-derived series
    are refreshed by one background thread every ``learning_refresh_s``)."""
    page: MetricsPage = request.app.state.metrics_page
    return Response(page.body(request.app.state.service), media_type=CONTENT_TYPE_LATEST)
