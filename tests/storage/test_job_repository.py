"""The job queue: coalescing, exactly-once claims under contention, leases and attempts."""

from __future__ import annotations

import multiprocessing
import threading
from collections import Counter
from datetime import UTC, datetime, timedelta

import pytest
from sqlalchemy.orm import Session, sessionmaker

from storage import job_repository
from storage.errors import IntegrityViolation, LeaseLostError, NotFoundError
from storage.tables import Job, JobStatus
from tests.storage.claimer import claim_until_empty

T0 = datetime(2024, 3, 1, 12, 0, tzinfo=UTC)
LEASE = 30.0


def add_queued_jobs(session_factory: sessionmaker[Session], n: int) -> list[str]:
    """``n`` queued learn jobs with increasing ``created_at``; enqueue would coalesce them."""
    with session_factory.begin() as session:
        jobs = [
            Job(kind="learn", status="queued", created_at=T0 + timedelta(seconds=i))
            for i in range(n)
        ]
        session.add_all(jobs)
        session.flush()
        return [job.id for job in jobs]


def claim(session_factory: sessionmaker[Session], worker: str, now: datetime) -> Job | None:
    """One claim as its own committed unit of work, like the worker does."""
    with session_factory.begin() as session:
        return job_repository.claim_next_job(session, worker, LEASE, now=now)


def claim_all(session_factory: sessionmaker[Session], worker: str) -> list[str]:
    """Claim until the queue is empty; return the ids this worker got."""
    got: list[str] = []
    while True:
        job = claim(session_factory, worker, datetime.now(UTC))
        if job is None:
            return got
        got.append(job.id)


def test_enqueue_coalesces_while_a_job_is_queued(session_factory: sessionmaker[Session]) -> None:
    with session_factory.begin() as session:
        first = job_repository.enqueue_learn_job(session, base_version=None)
        again = job_repository.enqueue_learn_job(session, base_version=None)
        assert again.id == first.id
    with session_factory.begin() as session:
        assert job_repository.enqueue_learn_job(session, None).id == first.id
    assert claim(session_factory, "w1", T0 + timedelta(days=1)) is not None
    with session_factory.begin() as session:
        # The queued one is now running: new examples need a new job.
        fresh = job_repository.enqueue_learn_job(session, None)
        assert fresh.id != first.id
        assert fresh.status == "queued" and fresh.attempts == 0 and fresh.max_attempts == 3


def test_concurrent_enqueues_create_one_job(session_factory: sessionmaker[Session]) -> None:
    barrier = threading.Barrier(4)
    ids: list[str] = []
    errors: list[BaseException] = []

    def enqueue() -> None:
        try:
            barrier.wait()
            with session_factory.begin() as session:
                ids.append(job_repository.enqueue_learn_job(session, None).id)
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=enqueue) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert errors == []
    assert len(set(ids)) == 1
    with session_factory() as session:
        assert len(job_repository.list_jobs(session, status="queued")) == 1


def test_on_job_queued_fires_after_a_commit_that_queued_a_job_only(
    session_factory: sessionmaker[Session],
) -> None:
    calls: list[int] = []
    job_repository.on_job_queued(session_factory, lambda: calls.append(1))
    with session_factory.begin() as session:
        job_repository.enqueue_learn_job(session, None)
        assert calls == []  # not before the job is visible to the worker
    assert calls == [1]
    with session_factory.begin() as session:  # coalesced into the queued job: still a wake
        job_repository.enqueue_learn_job(session, None)
    assert calls == [1, 1]
    with pytest.raises(RuntimeError), session_factory.begin() as session:
        job_repository.enqueue_learn_job(session, None)
        raise RuntimeError("rolled back")
    with session_factory.begin() as session:  # queues nothing, and the rollback left no flag
        session.get(Job, "no-such-job")
    assert calls == [1, 1]
    # a refused enqueue queued nothing (the transaction still commits)
    with session_factory.begin() as session, pytest.raises(NotFoundError):
        job_repository.enqueue_learn_job(session, base_version=5)
    assert calls == [1, 1]


def test_enqueue_refuses_unknown_base_version(session_factory: sessionmaker[Session]) -> None:
    with session_factory() as session, pytest.raises(NotFoundError):
        job_repository.enqueue_learn_job(session, base_version=5)


def test_claims_oldest_first_and_sets_the_lease(session_factory: sessionmaker[Session]) -> None:
    ids = add_queued_jobs(session_factory, 3)
    job = claim(session_factory, "w1", T0 + timedelta(minutes=1))
    assert job is not None
    assert job.id == ids[0]
    assert job.status == "running" and job.worker_id == "w1" and job.attempts == 1
    assert job.started_at == T0 + timedelta(minutes=1)
    assert job.lease_expires_at == T0 + timedelta(minutes=1, seconds=LEASE)


def test_threads_racing_claim_every_job_exactly_once(
    session_factory: sessionmaker[Session],
) -> None:
    ids = add_queued_jobs(session_factory, 20)
    barrier = threading.Barrier(4)
    results: dict[str, list[str]] = {}
    errors: list[BaseException] = []

    def worker(name: str) -> None:
        try:
            barrier.wait()
            results[name] = claim_all(session_factory, name)
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=worker, args=(f"w{i}",)) for i in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert errors == []
    claimed = [job_id for got in results.values() for job_id in got]
    assert Counter(claimed) == Counter(ids)  # all 20, none twice
    with session_factory() as session:
        jobs = job_repository.list_jobs(session, limit=100)
        assert all(job.status == "running" and job.attempts == 1 for job in jobs)
        owner = {job_id: name for name, got in results.items() for job_id in got}
        assert all(job.worker_id == owner[job.id] for job in jobs)


@pytest.mark.slow
def test_processes_racing_claim_every_job_exactly_once(
    engine_url: str, session_factory: sessionmaker[Session]
) -> None:
    ids = add_queued_jobs(session_factory, 20)
    context = multiprocessing.get_context("spawn")
    ready = context.Barrier(5)  # 4 workers + this process: all start claiming together
    out = context.Queue()
    processes = [
        context.Process(target=claim_until_empty, args=(engine_url, f"p{i}", ready, out))
        for i in range(4)
    ]
    for process in processes:
        process.start()
    ready.wait(timeout=120)
    got = [out.get(timeout=120) for _ in processes]
    for process in processes:
        process.join(timeout=60)
        assert process.exitcode == 0
    assert Counter(job_id for chunk in got for job_id in chunk) == Counter(ids)


def test_expired_lease_is_reclaimed_then_fails_after_max_attempts(
    session_factory: sessionmaker[Session],
) -> None:
    (job_id,) = add_queued_jobs(session_factory, 1)
    first = claim(session_factory, "w1", T0)
    assert first is not None and first.attempts == 1
    # Lease still valid: nobody else may take it.
    assert claim(session_factory, "w2", T0 + timedelta(seconds=LEASE - 1)) is None
    # w1 died; after the lease another worker re-claims it, counting a second attempt.
    later = T0 + timedelta(seconds=LEASE + 1)
    second = claim(session_factory, "w2", later)
    assert second is not None
    assert (second.id, second.worker_id, second.attempts) == (job_id, "w2", 2)
    third = claim(session_factory, "w3", later + timedelta(seconds=LEASE + 1))
    assert third is not None and third.attempts == 3
    # The third (= max_attempts) lease expires too: the job fails instead of a 4th claim.
    assert claim(session_factory, "w4", later + timedelta(seconds=3 * LEASE)) is None
    with session_factory() as session:
        failed = job_repository.get_job(session, job_id)
        assert failed.status == "failed"
        assert failed.error is not None and "attempt 3 of 3" in failed.error
        assert failed.finished_at is not None and failed.lease_expires_at is None


def test_exhausted_job_does_not_block_the_next_one(session_factory: sessionmaker[Session]) -> None:
    stuck, waiting = add_queued_jobs(session_factory, 2)
    with session_factory.begin() as session:
        job = session.get(Job, stuck)
        assert job is not None
        job.max_attempts = 1
    assert claim(session_factory, "w1", T0) is not None  # takes `stuck`, its only attempt
    nxt = claim(session_factory, "w2", T0 + timedelta(seconds=LEASE + 1))
    # `stuck` is failed on the way, `waiting` is handed out in the same call.
    assert nxt is not None and nxt.id == waiting
    with session_factory() as session:
        assert job_repository.get_job(session, stuck).status == "failed"


def test_heartbeat_extends_only_the_holders_lease(session_factory: sessionmaker[Session]) -> None:
    (job_id,) = add_queued_jobs(session_factory, 1)
    assert claim(session_factory, "w1", T0) is not None
    with session_factory.begin() as session:
        expires = job_repository.heartbeat(
            session, job_id, "w1", LEASE, now=T0 + timedelta(seconds=20)
        )
    assert expires == T0 + timedelta(seconds=20 + LEASE)
    # Extended: at T0 + LEASE + 1 the job is still w1's.
    assert claim(session_factory, "w2", T0 + timedelta(seconds=LEASE + 1)) is None
    # w1 stalls past its lease; w2 takes over; w1's late heartbeat must fail.
    assert claim(session_factory, "w2", T0 + timedelta(seconds=20 + LEASE + 1)) is not None
    with pytest.raises(LeaseLostError), session_factory.begin() as session:
        job_repository.heartbeat(session, job_id, "w1", LEASE)
    with pytest.raises(LeaseLostError), session_factory.begin() as session:
        job_repository.finish_job(session, job_id, "w1", "succeeded")
    with pytest.raises(NotFoundError), session_factory.begin() as session:
        job_repository.heartbeat(session, "no-such-job", "w1", LEASE)


def test_finish_records_the_outcome(session_factory: sessionmaker[Session]) -> None:
    (job_id,) = add_queued_jobs(session_factory, 1)
    assert claim(session_factory, "w1", T0) is not None
    with session_factory.begin() as session:
        with pytest.raises(IntegrityViolation):
            job_repository.finish_job(session, job_id, "w1", "running")
        done = job_repository.finish_job(
            session,
            job_id,
            "w1",
            JobStatus.SUCCEEDED,
            report={"accuracy": 0.9},
            message="need a second category",
            now=T0 + timedelta(seconds=5),
        )
        assert done.status == "succeeded"
        assert done.report == {"accuracy": 0.9}
        assert done.message == "need a second category"
        assert done.finished_at == T0 + timedelta(seconds=5)
        assert done.lease_expires_at is None
    # A finished job is never claimed again, even long after.
    assert claim(session_factory, "w2", T0 + timedelta(days=1)) is None
    with pytest.raises(LeaseLostError), session_factory.begin() as session:
        job_repository.heartbeat(session, job_id, "w1", LEASE)


def test_requeue_gives_the_job_back_without_using_an_attempt(
    session_factory: sessionmaker[Session],
) -> None:
    (job_id,) = add_queued_jobs(session_factory, 1)
    assert claim(session_factory, "w1", T0) is not None
    with session_factory.begin() as session:
        job = job_repository.requeue(session, job_id, "w1")
        assert (job.status, job.worker_id, job.attempts) == ("queued", None, 0)
        assert job.lease_expires_at is None
    again = claim(session_factory, "w2", T0 + timedelta(seconds=1))
    assert again is not None and (again.id, again.attempts) == (job_id, 1)
    with pytest.raises(LeaseLostError), session_factory.begin() as session:
        job_repository.requeue(session, job_id, "w1")


def test_list_jobs_newest_first_and_by_status(session_factory: sessionmaker[Session]) -> None:
    ids = add_queued_jobs(session_factory, 4)
    assert claim(session_factory, "w1", T0 + timedelta(hours=1)) is not None
    with session_factory() as session:
        assert [j.id for j in job_repository.list_jobs(session)] == ids[::-1]
        assert [j.id for j in job_repository.list_jobs(session, limit=2)] == ids[:1:-1]
        assert [j.id for j in job_repository.list_jobs(session, status="running")] == ids[:1]
        assert len(job_repository.list_jobs(session, status="queued")) == 3
        assert job_repository.list_jobs(session, kind="reembed") == []
        with pytest.raises(NotFoundError):
            job_repository.get_job(session, "missing")


def serial_claim(session_factory: sessionmaker[Session], worker: str, now: datetime) -> Job | None:
    with session_factory.begin() as session:
        return job_repository.claim_next_job(session, worker, LEASE, serial=True, now=now)


def test_serial_claims_run_one_job_of_a_kind_at_a_time_in_order(
    session_factory: sessionmaker[Session],
) -> None:
    ids = add_queued_jobs(session_factory, 3)
    with session_factory.begin() as session:
        # A row of another kind (the retired "reembed", which the schema still allows).
        reembed = Job(kind="reembed", status="queued", created_at=T0 + timedelta(seconds=9))
        session.add(reembed)
        session.flush()
        reembed_id = reembed.id
    now = T0 + timedelta(minutes=1)
    first = serial_claim(session_factory, "w1", now)
    assert first is not None and first.id == ids[0]
    # Another kind is independent; the next learn job waits for the running one.
    other = serial_claim(session_factory, "w2", now)
    assert other is not None and other.id == reembed_id
    assert serial_claim(session_factory, "w2", now) is None
    with session_factory.begin() as session:
        job_repository.finish_job(session, ids[0], "w1", "succeeded", now=now)
    second = serial_claim(session_factory, "w2", now)
    assert second is not None and second.id == ids[1]


def test_jobs_of_a_retired_kind_are_failed_not_claimed_as_learn_jobs(
    session_factory: sessionmaker[Session],
) -> None:
    ids = add_queued_jobs(session_factory, 1)
    now = T0 + timedelta(minutes=1)
    with session_factory.begin() as session:
        queued = Job(kind="reembed", status="queued", created_at=T0 - timedelta(seconds=5))
        held = Job(
            kind="reembed",
            status="running",
            attempts=1,
            created_at=T0,
            lease_expires_at=now + timedelta(seconds=LEASE),
            worker_id="old",
        )
        session.add_all([queued, held])
        session.flush()
        queued_id, held_id = queued.id, held.id
    with session_factory.begin() as session:
        claimed = job_repository.claim_next_job(session, "w1", LEASE, kinds=("learn",), now=now)
        assert claimed is not None and claimed.id == ids[0]  # the older reembed row is skipped
        assert job_repository.fail_retired_jobs(session, now=now) == 1
        assert job_repository.fail_retired_jobs(session, now=now) == 0
    with session_factory() as session:
        failed = job_repository.get_job(session, queued_id)
        assert failed.status == "failed" and failed.finished_at == now
        assert "den3d reembed" in (failed.error or "")
        # One whose lease still runs is left to its worker until the lease expires.
        assert job_repository.get_job(session, held_id).status == "running"
    with session_factory.begin() as session:
        later = now + timedelta(seconds=2 * LEASE)
        assert job_repository.fail_retired_jobs(session, now=later) == 1
        assert job_repository.get_job(session, ids[0]).status == "running"  # learn: untouched


def test_serial_claim_reclaims_an_expired_job_before_the_next(
    session_factory: sessionmaker[Session],
) -> None:
    ids = add_queued_jobs(session_factory, 2)
    now = T0 + timedelta(minutes=1)
    assert serial_claim(session_factory, "dead", now) is not None
    # Its lease runs out: the dead worker's job is taken over, the queued one still waits.
    later = now + timedelta(seconds=LEASE + 1)
    again = serial_claim(session_factory, "w2", later)
    assert again is not None and again.id == ids[0] and again.attempts == 2
    assert serial_claim(session_factory, "w3", later) is None


def test_threads_racing_serial_claims_never_run_two_at_once(
    session_factory: sessionmaker[Session],
) -> None:
    ids = add_queued_jobs(session_factory, 8)
    barrier = threading.Barrier(4)
    done: list[str] = []
    overlaps: list[int] = []
    errors: list[BaseException] = []

    def worker(name: str) -> None:
        try:
            barrier.wait()
            idle = 0
            while idle < 50:
                job = serial_claim(session_factory, name, datetime.now(UTC))
                if job is None:
                    idle += 1
                    continue
                idle = 0
                done.append(job.id)  # before finishing: the next claim waits for that
                with session_factory() as session:
                    running = job_repository.list_jobs(session, 100, "running")
                    overlaps.append(len(running))
                with session_factory.begin() as session:
                    job_repository.finish_job(session, job.id, name, "succeeded")
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=worker, args=(f"w{i}",)) for i in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert errors == []
    assert done == ids  # each once, oldest first
    assert set(overlaps) == {1}


def test_finished_among_names_the_ended_jobs_only(session_factory: sessionmaker[Session]) -> None:
    with session_factory.begin() as session:
        done = job_repository.enqueue_learn_job(session, None)
    with session_factory.begin() as session:
        claimed = job_repository.claim_next_job(session, "w", lease_seconds=60)
        assert claimed is not None and claimed.id == done.id
        job_repository.finish_job(session, done.id, "w", status="succeeded")
        queued = job_repository.enqueue_learn_job(session, None)
    with session_factory() as session:
        found = job_repository.finished_among(session, [done.id, queued.id, "no-such-job"])
    assert found == {done.id}
