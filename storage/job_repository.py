"""Background jobs: a queue with leases, safe for several worker processes.

A worker claims a job for ``lease_seconds`` and must :func:`heartbeat` before the lease runs
out. A job whose lease expired (its worker died) is claimable again; each claim counts one
attempt and a job whose lease expires on its last attempt becomes ``failed``.

Exactly-once claiming rests on two things: the row is locked while it is chosen
(``SELECT ... FOR UPDATE SKIP LOCKED`` on PostgreSQL; on SQLite the session already holds the
single write lock because it began with ``BEGIN IMMEDIATE``, see :mod:`storage.db`), and the
UPDATE that takes the job re-checks that it is still claimable and unchanged (compare-and-set),
so even a session without those locks cannot take a job twice.

Serial claims (``serial=True``, used by the learning worker) run jobs of one kind one at a
time, oldest first (see :func:`_claimable`): learning is serialised, so every learned version
is a child of the version before it, and a job enqueued while another runs waits for it and
then learns what was taught in the meantime.

Times come from the application clock (``now`` parameters exist for tests); run workers on
hosts with synchronised clocks.
"""

from __future__ import annotations

from collections.abc import Callable, Collection
from datetime import UTC, datetime, timedelta
from typing import Any

from sqlalchemy import ColumnElement, and_, case, event, exists, func, or_, select, update
from sqlalchemy.orm import Session, aliased, sessionmaker

from storage.db import rowcount
from storage.errors import IntegrityViolation, LeaseLostError, NotFoundError
from storage.example_repository import chunked
from storage.tables import Job, JobKind, JobOutcome, JobStatus, ModelVersion, utcnow

#: Default number of claims a job gets before an expired lease fails it.
DEFAULT_MAX_ATTEMPTS = 3

#: First half of the PostgreSQL advisory lock key that serialises enqueues ("d3d3" in ASCII);
#: the second half is the job kind's index, so enqueues of different kinds would not wait on
#: each other.
ENQUEUE_LOCK_KEY = 0x64336433

#: How many compare-and-set misses a claim tolerates before reporting "nothing to claim".
MAX_CLAIM_ROUNDS = 100

_FINAL_STATUSES = (JobStatus.SUCCEEDED.value, JobStatus.FAILED.value)


def enqueue_learn_job(
    session: Session, base_version: int | None, *, max_attempts: int = DEFAULT_MAX_ATTEMPTS
) -> Job:
    """A queued learn job: the one already waiting, if any, else a new one (flushed).

    Coalescing means a burst of teach requests yields one learn job, which learns everything
    pending when it runs. A running job does not count: examples taught while it runs need
    another job. An existing job keeps its own ``base_version``.
    """
    return _enqueue(session, JobKind.LEARN, base_version, max_attempts)


_QUEUED = "den3d.job_queued"  # session.info: this transaction queued (or joined) a job


def on_job_queued(sessions: sessionmaker[Session], callback: Callable[[], None]) -> None:
    """Call ``callback`` after each transaction of ``sessions`` that queued a job commits (not
    after a rollback): ``den3d serve`` wakes its worker with it (service/learning/wake.py)."""

    def committed(session: Session) -> None:
        if session.info.pop(_QUEUED, False):
            callback()

    def rolled_back(session: Session, _transaction: Any) -> None:
        session.info.pop(_QUEUED, None)

    event.listen(sessions, "after_commit", committed)
    event.listen(sessions, "after_soft_rollback", rolled_back)


def _enqueue(session: Session, kind: JobKind, base_version: int | None, max_attempts: int) -> Job:
    if max_attempts < 1:
        raise IntegrityViolation(f"max_attempts must be at least 1, got {max_attempts}")
    if base_version is not None and session.get(ModelVersion, base_version) is None:
        raise NotFoundError(f"model version {base_version} not found")
    session.info[_QUEUED] = True  # read by on_job_queued's listener when this commits
    if session.get_bind().dialect.name == "postgresql":
        # Without it two concurrent enqueues would both see no queued job and both insert.
        # Transaction-scoped, so it is released when the caller's unit of work ends.
        kind_index = list(JobKind).index(kind)
        session.execute(select(func.pg_advisory_xact_lock(ENQUEUE_LOCK_KEY, kind_index)))
    existing = session.scalars(
        select(Job)
        .where(Job.kind == kind.value, Job.status == JobStatus.QUEUED.value)
        .order_by(Job.created_at, Job.id)
        .limit(1)
    ).first()
    if existing is not None:
        return existing
    job = Job(
        kind=kind.value,
        status=JobStatus.QUEUED.value,
        base_version=base_version,
        attempts=0,
        max_attempts=max_attempts,
        created_at=utcnow(),
    )
    session.add(job)
    session.flush()
    return job


def _claimable(now: datetime, *, serial: bool) -> ColumnElement[bool]:
    """Queued or lease-expired; with ``serial`` also first in line of its kind.

    Serial claims run one job per kind at a time: two learn jobs running at once would each
    build a child of the same active version, and the one committing last would move the
    pointer to a head that lacks the other's categories. So a job waits while another job of
    its kind runs (even one whose lease expired: that one is re-claimed first) or is queued
    ahead of it.
    """
    free = or_(
        Job.status == JobStatus.QUEUED.value,
        and_(Job.status == JobStatus.RUNNING.value, Job.lease_expires_at < now),
    )
    if not serial:
        return free
    other = aliased(Job)
    ahead = exists().where(
        other.kind == Job.kind,
        other.id != Job.id,
        or_(
            other.status == JobStatus.RUNNING.value,
            and_(
                other.status == JobStatus.QUEUED.value,
                or_(
                    other.created_at < Job.created_at,
                    and_(other.created_at == Job.created_at, other.id < Job.id),
                ),
            ),
        ),
    )
    return and_(free, ~ahead)


def claim_next_job(
    session: Session,
    worker_id: str,
    lease_seconds: float,
    *,
    kinds: Collection[str] | None = None,
    serial: bool = False,
    now: datetime | None = None,
) -> Job | None:
    """Claim the oldest claimable job for ``worker_id``, or return ``None``.

    Claimable: queued, or running with an expired lease. The claim sets ``running``, the worker,
    ``started_at`` (start of this attempt), a lease until ``now + lease_seconds`` and
    ``attempts + 1``. An expired job that has used all ``max_attempts`` is marked ``failed`` on
    the way. With ``serial=True`` (what the learning worker uses) a job is only claimable when
    no other job of its kind is running and none is queued ahead of it, so jobs of one kind run
    one at a time in order. The caller must commit promptly so other workers see the claim; on
    SQLite use a session from :func:`storage.db.make_session_factory` without ``read_only``.
    """
    now = now or utcnow()
    lease = timedelta(seconds=lease_seconds)
    for _ in range(MAX_CLAIM_ROUNDS):
        query = select(Job.id, Job.status, Job.attempts, Job.max_attempts).where(
            _claimable(now, serial=serial)
        )
        if kinds is not None:
            query = query.where(Job.kind.in_(list(kinds)))
        candidate = session.execute(
            query.order_by(Job.created_at, Job.id).limit(1).with_for_update(skip_locked=True)
        ).one_or_none()
        if candidate is None:
            return None
        unchanged = update(Job).where(
            Job.id == candidate.id,
            Job.status == candidate.status,
            Job.attempts == candidate.attempts,
            _claimable(now, serial=serial),
        )
        if candidate.status == JobStatus.RUNNING.value and (
            candidate.attempts >= candidate.max_attempts
        ):
            session.execute(
                unchanged.values(
                    status=JobStatus.FAILED.value,
                    error=(
                        f"lease expired on attempt {candidate.attempts} of "
                        f"{candidate.max_attempts}: the worker stopped heart-beating"
                    ),
                    lease_expires_at=None,
                    finished_at=now,
                )
            )
            continue
        claimed = session.execute(
            unchanged.values(
                status=JobStatus.RUNNING.value,
                worker_id=worker_id,
                attempts=candidate.attempts + 1,
                started_at=now,
                lease_expires_at=now + lease,
            )
        )
        if rowcount(claimed) == 1:
            return session.get(Job, candidate.id, populate_existing=True)
    return None


def fail_retired_jobs(session: Session, *, now: datetime | None = None) -> int:
    """Fail every claimable job of a kind no worker runs (:data:`RETIRED_JOB_KINDS`, rows the
    schema still allows); returns how many. Such a row is never claimed, so without this it
    would wait in the queue forever."""
    now = now or utcnow()
    result = session.execute(
        update(Job)
        .where(Job.kind.not_in([k.value for k in JobKind]), _claimable(now, serial=False))
        .values(
            status=JobStatus.FAILED.value,
            error=(
                "no worker runs jobs of this kind: re-embedding runs inline with `den3d reembed`"
            ),
            lease_expires_at=None,
            finished_at=now,
        )
    )
    return rowcount(result)


def _held_by(job_id: str, worker_id: str) -> ColumnElement[bool]:
    return and_(Job.id == job_id, Job.worker_id == worker_id, Job.status == JobStatus.RUNNING.value)


def _raise_not_held(session: Session, job_id: str, worker_id: str) -> None:
    job = session.get(Job, job_id, populate_existing=True)
    if job is None:
        raise NotFoundError(f"job {job_id} not found")
    raise LeaseLostError(
        f"worker {worker_id} no longer holds job {job_id}: it is {job.status}"
        f" (worker {job.worker_id})"
    )


def heartbeat(
    session: Session,
    job_id: str,
    worker_id: str,
    lease_seconds: float,
    *,
    now: datetime | None = None,
) -> datetime:
    """Extend the lease of a job ``worker_id`` holds; return the new expiry.

    Raises :class:`LeaseLostError` if the job was re-claimed by another worker or is no
    longer running (the worker should stop), :class:`NotFoundError` if it does not exist.
    """
    expires = (now or utcnow()) + timedelta(seconds=lease_seconds)
    result = session.execute(
        update(Job).where(_held_by(job_id, worker_id)).values(lease_expires_at=expires)
    )
    if rowcount(result) == 0:
        _raise_not_held(session, job_id, worker_id)
    return expires


def finish_job(
    session: Session,
    job_id: str,
    worker_id: str,
    status: str,
    *,
    result_version: int | None = None,
    report: dict[str, Any] | None = None,
    error: str | None = None,
    message: str | None = None,
    outcome: str | None = None,
    now: datetime | None = None,
) -> Job:
    """Record the outcome (``succeeded`` or ``failed``) of a job ``worker_id`` holds.

    ``message`` is for the client ("need a second category"), ``error`` for operators;
    ``outcome`` (a :class:`JobOutcome`, succeeded jobs only) says whether anything was learned.
    Raises :class:`LeaseLostError` / :class:`NotFoundError` as :func:`heartbeat` does.
    """
    if status not in _FINAL_STATUSES:
        raise IntegrityViolation(f"a job finishes as one of {_FINAL_STATUSES}, not {status!r}")
    if outcome is not None and (
        status != JobStatus.SUCCEEDED.value or outcome not in {o.value for o in JobOutcome}
    ):
        raise IntegrityViolation(f"outcome {outcome!r} is for succeeded jobs, one of JobOutcome")
    result = session.execute(
        update(Job)
        .where(_held_by(job_id, worker_id))
        .values(
            status=JobStatus(status).value,
            result_version=result_version,
            report=report,
            error=error,
            message=message,
            outcome=outcome,
            lease_expires_at=None,
            finished_at=now or utcnow(),
        )
    )
    if rowcount(result) == 0:
        _raise_not_held(session, job_id, worker_id)
    return get_job(session, job_id)


def requeue(session: Session, job_id: str, worker_id: str) -> Job:
    """Give a held job back to the queue (graceful shutdown); the attempt is refunded.

    A worker stopped on purpose did not fail the job, so it should not use up an attempt.
    Raises :class:`LeaseLostError` / :class:`NotFoundError` as :func:`heartbeat` does.
    """
    result = session.execute(
        update(Job)
        .where(_held_by(job_id, worker_id))
        .values(
            status=JobStatus.QUEUED.value,
            worker_id=None,
            lease_expires_at=None,
            started_at=None,
            attempts=case((Job.attempts > 0, Job.attempts - 1), else_=0),
        )
    )
    if rowcount(result) == 0:
        _raise_not_held(session, job_id, worker_id)
    return get_job(session, job_id)


def get_job(session: Session, job_id: str) -> Job:
    """The job with this id (freshly read); :class:`NotFoundError` if there is none."""
    job = session.get(Job, job_id, populate_existing=True)
    if job is None:
        raise NotFoundError(f"job {job_id} not found")
    return job


def finished_among(session: Session, job_ids: Collection[str]) -> set[str]:
    """Those of ``job_ids`` that have ended (succeeded or failed); unknown ids are not."""
    out: set[str] = set()
    for chunk in chunked(sorted(set(job_ids))):
        query = select(Job.id).where(Job.id.in_(chunk), Job.status.in_(_FINAL_STATUSES))
        out.update(session.scalars(query))
    return out


def list_jobs(
    session: Session,
    limit: int = 50,
    status: str | None = None,
    *,
    kind: str | None = None,
    offset: int = 0,
) -> list[Job]:
    """Jobs newest first, optionally only those with ``status`` and/or ``kind``."""
    query = select(Job).order_by(Job.created_at.desc(), Job.id.desc()).limit(limit).offset(offset)
    if status is not None:
        query = query.where(Job.status == status)
    if kind is not None:
        query = query.where(Job.kind == kind)
    return list(session.scalars(query))


def count_by_status(session: Session, *, kind: str | None = None) -> dict[str, int]:
    """How many jobs (of ``kind``, or all) are in each status; every status is a key."""
    query = select(Job.status, func.count()).group_by(Job.status)
    if kind is not None:
        query = query.where(Job.kind == kind)
    counts = {status.value: 0 for status in JobStatus}
    for status, n in session.execute(query).all():
        counts[str(status)] = int(n)
    return counts


def oldest_queued_at(session: Session, *, kind: str | None = None) -> datetime | None:
    """``created_at`` of the oldest queued job (of ``kind``, or any), ``None`` if none waits."""
    query = select(func.min(Job.created_at)).where(Job.status == JobStatus.QUEUED.value)
    if kind is not None:
        query = query.where(Job.kind == kind)
    value = session.execute(query).scalar_one_or_none()
    if value is None:
        return None
    # func.min() bypasses the column type on SQLite: re-attach UTC as UTCDateTime would.
    if isinstance(value, str):
        value = datetime.fromisoformat(value)
    return value if value.tzinfo is not None else value.replace(tzinfo=UTC)


def finished_learn_jobs_since(
    session: Session, since: datetime | None, *, limit: int = 1000
) -> list[tuple[str, datetime, datetime]]:
    """``(id, started_at, finished_at)`` of succeeded learn jobs finished at or after ``since``.

    Oldest first, at most ``limit``; for turning job durations into a histogram incrementally
    (the caller skips ids it has already seen in the overlap at ``since``).
    """
    query = select(Job.id, Job.started_at, Job.finished_at).where(
        Job.kind == JobKind.LEARN.value,
        Job.status == JobStatus.SUCCEEDED.value,
        Job.started_at.is_not(None),
        Job.finished_at.is_not(None),
    )
    if since is not None:
        query = query.where(Job.finished_at >= since)
    rows = session.execute(query.order_by(Job.finished_at, Job.id).limit(limit)).all()
    return [(str(r.id), r.started_at, r.finished_at) for r in rows]
