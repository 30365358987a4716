"""What ``/readyz`` and ``/metrics`` reuse between calls: one shared database round trip and
one rendering of the metrics registry, so that however often probes and scrapers call, the
serving path pays for at most one of each per second."""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable

from prometheus_client import generate_latest
from starlette.concurrency import run_in_threadpool

from service.errors import Unavailable
from service.observability.metrics import Metrics
from service.runtime.core import Den3dService

log = logging.getLogger("den3d.app")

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
