"""``/healthz``, ``/readyz``, ``/metrics``: probes and scrapers, no key (see the security review).

None of them may cost the serving path anything measurable, however often they are called:
``/metrics`` renders the app's registry, whose database-derived series are cached
by :class:`service.learning.learning_monitor.LearningMonitor`; ``/readyz`` reads the same cache
for its ``learning`` field, and its database round trip is shared: at most one is in flight per
process and its answer is reused for :data:`service.api.probes.DB_CHECK_REUSE_S`. Nothing here
waits on the thread pool that recognize and teach use, except that one shared connectivity
check and, only while an upgrade moves the stored examples to a new feature pipeline, its
cached status (``upgrade``).

Readiness (HTTP 200 vs 503) is the database, the backbone and an active head: what recognize
needs. The learning side (workers alive, queued jobs, a supervisor that gave up) is reported in
``learning`` but never fails readiness, in the single-process or the fleet case: taking a
replica out of the load balancer because no worker runs would stop recognize as well and
cure nothing, since no API replica can start a worker elsewhere. Alert on
``learning.status == "degraded"`` or on ``den3d_learning_workers_alive == 0`` instead.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Any

from fastapi import APIRouter
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST
from starlette.concurrency import run_in_threadpool

from service.api.deps import DbCheckDep, LearningMonitorDep, MetricsPageDep, ServiceDep
from service.api.schemas import Health, Learning, Ready, Upgrade
from service.learning.learning_monitor import LearningHealth
from service.runtime.core import Den3dService

log = logging.getLogger("den3d.app")

router = APIRouter(tags=["health"])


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
async def readyz(service: ServiceDep, check: DbCheckDep, monitor: LearningMonitorDep) -> Any:
    """Database reachable, backbone and an active head loaded; ``learning`` reports workers
    and queued jobs without affecting readiness (degraded learning still answers 200)."""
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
async def metrics(service: ServiceDep, page: MetricsPageDep) -> Response:
    """Prometheus metrics (rendered from memory at most once a second; database-derived series
    are refreshed by one background thread every ``learning_refresh_s``)."""
    return Response(page.body(service), media_type=CONTENT_TYPE_LATEST)
