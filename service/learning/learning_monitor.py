"""The learning side as an API process sees it, read from the database by ONE background thread.

``/metrics`` and ``/readyz`` must cost the serving path nothing measurable however often they are
called (100 looping scrapers that each queried the database pushed recognize to a median of seconds;
``examples/bench_scrape_load.py`` measures it). So :class:`LearningMonitor` reads everything
database-derived every ``learning_refresh_s`` on its own thread, through a catalog on read-only
sessions (:class:`service.runtime.catalog.Catalog`), and keeps the answer in memory: a scrape
renders the
cached registry, a probe reads the cached :class:`LearningSnapshot`.

What it reads: workers alive and busy (their heartbeats, :mod:`storage.worker_repository`),
jobs by status, the oldest queued job, the rehearsal store size, and each newly finished learn
job's duration, observed once into the real histogram ``den3d_learning_job_seconds``.

The histogram is fleet-wide: it counts every succeeded learn job in the database (all of them,
also those before this process started), so every API replica exports the same numbers. Query it
per replica or with ``max without (instance)``, never ``sum``, across replicas.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import datetime, timedelta

from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

from service.learning.supervisor import SupervisorState, SupervisorStatus, current_supervisor
from service.observability.metrics import Metrics
from service.runtime.catalog import Catalog
from storage.tables import JobStatus, utcnow

log = logging.getLogger("den3d.learning")

#: Finished jobs are re-read this far behind the newest one seen (a job whose commit landed
#: after a later-stamped one is still counted once; seen ids are skipped).
_OVERLAP = timedelta(seconds=30)


@dataclass(frozen=True)
class LearningSnapshot:
    """The database-derived learning numbers at ``read_at`` (UTC)."""

    read_at: datetime
    workers_alive: int
    workers_busy: int
    jobs: dict[str, int]
    oldest_queued_at: datetime | None
    rehearsal_examples: int
    versions: dict[str, int] = field(default_factory=dict)  # by decision

    @property
    def jobs_queued(self) -> int:
        return self.jobs.get(JobStatus.QUEUED.value, 0)

    def read_age_s(self, now: datetime | None = None) -> float:
        """Seconds since these numbers were read, as of ``now``."""
        return ((now or utcnow()) - self.read_at).total_seconds()

    def oldest_queued_age_s(self, now: datetime | None = None) -> float | None:
        """Seconds the oldest queued job has waited, as of ``now`` (not of the read)."""
        if self.oldest_queued_at is None:
            return None
        return max(0.0, ((now or utcnow()) - self.oldest_queued_at).total_seconds())


@dataclass(frozen=True)
class LearningHealth:
    """What ``/readyz`` says about learning (see :func:`assess`)."""

    status: str  # ok | degraded | unknown
    detail: str | None
    snapshot: LearningSnapshot | None
    supervisor: SupervisorStatus | None = field(default=None)


def assess(
    snapshot: LearningSnapshot | None,
    supervisor: SupervisorStatus | None,
    *,
    error: str | None = None,
    now: datetime | None = None,
) -> LearningHealth:
    """Decide ``ok`` / ``degraded`` / ``unknown``; readiness itself does not depend on it.

    Degraded: the supervising ``den3d serve`` gave up on its worker, or no worker has beaten
    recently (teaches are stored and queue up, nothing is learned until a worker runs).
    Unknown: the numbers could not be read yet (database down since start-up).
    """
    if supervisor is not None and supervisor.state == SupervisorState.GIVEN_UP:
        return LearningHealth("degraded", supervisor.detail, snapshot, supervisor)
    if snapshot is None:
        why = error or "not read yet"
        return LearningHealth("unknown", f"learning state unknown: {why}", None, supervisor)
    if snapshot.workers_alive == 0:
        queued = snapshot.jobs.get(JobStatus.QUEUED.value, 0)
        age = snapshot.oldest_queued_age_s(now)
        waiting = (
            f"; {queued} job(s) queued, the oldest for {age:.0f} s"
            if queued and age is not None
            else ""
        )
        if supervisor is not None and supervisor.state != SupervisorState.STOPPED:
            hint = "den3d serve is restarting its worker"
        else:
            hint = "start a den3d worker"
        detail = f"no learning worker alive{waiting} ({hint})"
        return LearningHealth("degraded", detail, snapshot, supervisor)
    return LearningHealth("ok", None, snapshot, supervisor)


class LearningMonitor:
    """Refreshes a :class:`LearningSnapshot` and the learning histogram every ``interval_s``."""

    def __init__(
        self,
        catalog: Catalog,
        metrics: Metrics,
        *,
        interval_s: float,
        stale_after_s: float,
        on_refresh: Callable[[], None] | None = None,
    ) -> None:
        self._catalog = catalog
        self._metrics = metrics
        self._interval = interval_s
        self._stale_after = stale_after_s
        self._snapshot: LearningSnapshot | None = None
        self.last_error: str | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._watermark: datetime | None = None
        self._seen: dict[str, datetime] = {}
        self._lock = threading.Lock()  # refresh() from tests and the thread never overlap
        self.collector = LearningCollector(self)
        self.refreshes = 0
        #: Called after each successful read (the app drops its rendered /metrics page).
        self.on_refresh = on_refresh

    @property
    def snapshot(self) -> LearningSnapshot | None:
        return self._snapshot

    def health(self) -> LearningHealth:
        """For ``/readyz``: memory only."""
        supervisor = current_supervisor()
        return assess(
            self._snapshot,
            supervisor.status() if supervisor is not None else None,
            error=self.last_error,
        )

    def start(self) -> None:
        self._thread = threading.Thread(
            target=self._run, name="den3d-learning-monitor", daemon=True
        )
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)

    def _run(self) -> None:
        # The first read is the caller's (the lifespan, before the first request).
        while not self._stop.wait(self._interval):
            self.refresh()

    def refresh(self) -> bool:
        """Read the database once; keep the previous snapshot when that fails. Whether it worked."""
        with self._lock:
            try:
                self._snapshot = self._read()
            except Exception as exc:  # never let the thread die; /readyz reports the age
                self.last_error = "database unavailable"
                self._metrics.learning_refresh_errors.inc()
                log.debug("learning monitor: %s", exc)
                return False
            self.last_error = None
            self.refreshes += 1
        if self.on_refresh is not None:
            self.on_refresh()
        return True

    def _read(self) -> LearningSnapshot:
        now = utcnow()
        counts = self._catalog.learning_counts(self._stale_after, now=now)
        self._observe_finished()
        return LearningSnapshot(
            now,
            counts.workers_alive,
            counts.workers_busy,
            counts.jobs,
            counts.oldest_queued_at,
            counts.examples,
            counts.versions,
        )

    def _observe_finished(self) -> None:
        while True:
            since = self._watermark - _OVERLAP if self._watermark is not None else None
            rows = self._catalog.finished_learn_jobs_since(since)
            fresh = [r for r in rows if r[0] not in self._seen]
            for job_id, started, finished in fresh:
                seconds = (finished - started).total_seconds()
                self._metrics.job_seconds.observe(max(0.0, seconds))
                self._seen[job_id] = finished
                if self._watermark is None or finished > self._watermark:
                    self._watermark = finished
            if self._watermark is not None:
                horizon = self._watermark - 2 * _OVERLAP
                self._seen = {k: v for k, v in self._seen.items() if v >= horizon}
            if len(rows) < 1000 or not fresh:
                return


class LearningCollector(Collector):
    """Renders the cached snapshot and the supervisor's state at scrape time (no database)."""

    def __init__(self, monitor: LearningMonitor) -> None:
        self._monitor = monitor

    def collect(self) -> Iterator[Metric]:
        snap = self._monitor.snapshot
        if snap is not None:
            now = utcnow()
            yield _gauge(
                "den3d_learning_workers_alive",
                "Learning workers (whole fleet) whose database heartbeat is recent",
                snap.workers_alive,
            )
            yield _gauge(
                "den3d_learning_workers_busy", "Of those, workers running a job", snap.workers_busy
            )
            yield _gauge(
                "den3d_learning_oldest_queued_job_age_seconds",
                "How long the oldest queued job has waited (0 when none waits)",
                snap.oldest_queued_age_s(now) or 0.0,
            )
            jobs = GaugeMetricFamily(
                "den3d_learning_jobs", "Learning jobs by status", labels=["status"]
            )
            for job_status, n in sorted(snap.jobs.items()):
                jobs.add_metric([job_status], n)
            yield jobs
            versions = GaugeMetricFamily(
                "den3d_model_versions",
                "Model versions by decision: promoted (went live), held (the auto policy kept "
                "it back: old categories lost held-out accuracy), candidate (waiting for an "
                "admin), discarded",
                labels=["decision"],
            )
            for decision, n in sorted(snap.versions.items()):
                versions.add_metric([decision], n)
            yield versions
            yield _gauge(
                "den3d_rehearsal_examples",
                "Stored examples (rehearsal store size)",
                snap.rehearsal_examples,
            )
            yield _gauge(
                "den3d_learning_stats_age_seconds",
                "Age of the database-derived learning numbers above (refreshed every "
                "learning_refresh_s by one background thread)",
                (now - snap.read_at).total_seconds(),
            )
        supervisor = current_supervisor()
        if supervisor is not None:
            sup = supervisor.status()
            restarts = CounterMetricFamily(
                "den3d_worker_supervisor_restarts",
                "Times den3d serve restarted its learning worker after it died",
            )
            restarts.add_metric([], sup.restarts)
            yield restarts
            yield _gauge(
                "den3d_worker_supervisor_given_up",
                "1 when den3d serve stopped restarting its crashing worker (see the log)",
                1.0 if sup.state == SupervisorState.GIVEN_UP else 0.0,
            )


def _gauge(name: str, doc: str, value: float) -> GaugeMetricFamily:
    return GaugeMetricFamily(name, doc, value=value)
