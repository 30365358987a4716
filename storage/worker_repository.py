"""Learning-worker heartbeats: which workers are alive, idle or busy, across the whole fleet.

Every worker (the one ``den3d serve`` supervises and every ``den3d worker`` of a fleet) upserts
its row every few seconds with :func:`beat` and deletes it on a clean stop with :func:`remove`.
A worker killed with ``kill -9`` (or by the OOM killer) leaves its row behind; it stops counting
as alive once ``last_beat_at`` is older than the reader's ``stale_after_s``, and
:func:`prune` deletes such rows once they are old enough to be of no interest.

This is presence only; who holds which job is still decided by the job lease
(:mod:`storage.job_repository`), never by this table.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timedelta

from sqlalchemy import delete, func, select, update
from sqlalchemy.orm import Session

from storage.db import rowcount
from storage.errors import IntegrityViolation
from storage.tables import WorkerHeartbeat, WorkerState, utcnow


@dataclass(frozen=True)
class WorkersSeen:
    """Counts of workers whose last heartbeat is recent enough."""

    alive: int
    busy: int


def beat(
    session: Session,
    worker_id: str,
    *,
    host: str,
    pid: int,
    state: str,
    job_id: str | None = None,
    now: datetime | None = None,
) -> None:
    """Record that ``worker_id`` is alive and ``state`` (idle | busy, with the job it holds).

    An UPDATE first and an INSERT only for a new worker (the first beat, or after its row was
    pruned): portable across SQLite and PostgreSQL and race-free because a worker id is only
    ever written by its own worker.
    """
    if state not in {s.value for s in WorkerState}:
        raise IntegrityViolation(f"worker state must be idle or busy, not {state!r}")
    now = now or utcnow()
    result = session.execute(
        update(WorkerHeartbeat)
        .where(WorkerHeartbeat.worker_id == worker_id)
        .values(state=state, job_id=job_id, last_beat_at=now)
    )
    if rowcount(result) == 0:
        session.add(
            WorkerHeartbeat(
                worker_id=worker_id,
                host=host,
                pid=pid,
                state=state,
                job_id=job_id,
                started_at=now,
                last_beat_at=now,
            )
        )
        session.flush()


def remove(session: Session, worker_id: str) -> bool:
    """Delete ``worker_id``'s row (a clean stop); whether there was one."""
    result = session.execute(delete(WorkerHeartbeat).where(WorkerHeartbeat.worker_id == worker_id))
    return rowcount(result) > 0


def count_alive(
    session: Session, stale_after_s: float, *, now: datetime | None = None
) -> WorkersSeen:
    """Workers that beat within the last ``stale_after_s`` seconds, and how many are busy."""
    since = (now or utcnow()) - timedelta(seconds=stale_after_s)
    rows = session.execute(
        select(WorkerHeartbeat.state, func.count())
        .where(WorkerHeartbeat.last_beat_at >= since)
        .group_by(WorkerHeartbeat.state)
    ).all()
    counts = {str(state): int(n) for state, n in rows}
    return WorkersSeen(alive=sum(counts.values()), busy=counts.get(WorkerState.BUSY.value, 0))


def list_workers(session: Session) -> list[WorkerHeartbeat]:
    """Every heartbeat row, most recent beat first (alive and stale alike)."""
    return list(
        session.scalars(
            select(WorkerHeartbeat).order_by(
                WorkerHeartbeat.last_beat_at.desc(), WorkerHeartbeat.worker_id
            )
        )
    )


def prune(session: Session, older_than_s: float, *, now: datetime | None = None) -> int:
    """Delete rows whose last beat is older than ``older_than_s`` (dead workers); how many."""
    before = (now or utcnow()) - timedelta(seconds=older_than_s)
    result = session.execute(delete(WorkerHeartbeat).where(WorkerHeartbeat.last_beat_at < before))
    return rowcount(result)
