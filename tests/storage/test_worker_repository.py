"""Worker heartbeats: beat, count alive and busy, remove on a clean stop, prune the dead."""

from __future__ import annotations

from datetime import timedelta

import pytest
from sqlalchemy.orm import Session, sessionmaker

from storage import job_repository, worker_repository
from storage.errors import IntegrityViolation
from storage.tables import utcnow


def test_beat_counts_alive_and_busy_until_the_beat_goes_stale(
    session_factory: sessionmaker[Session],
) -> None:
    t0 = utcnow()
    with session_factory.begin() as s:
        worker_repository.beat(s, "h:1", host="h", pid=1, state="idle", now=t0)
        worker_repository.beat(s, "h:2", host="h", pid=2, state="busy", job_id="j", now=t0)
    with session_factory() as s:
        seen = worker_repository.count_alive(s, 20, now=t0 + timedelta(seconds=5))
        assert (seen.alive, seen.busy) == (2, 1)
        # A worker killed with -9 stops beating: after stale_after_s it no longer counts.
        assert worker_repository.count_alive(s, 20, now=t0 + timedelta(seconds=21)).alive == 0
    with session_factory.begin() as s:
        # The second beat updates the row (no duplicate), with the new state.
        worker_repository.beat(s, "h:2", host="h", pid=2, state="idle", now=t0 + timedelta(30))
    with session_factory() as s:
        rows = worker_repository.list_workers(s)
        assert [r.worker_id for r in rows] == ["h:2", "h:1"]
        assert (rows[0].state, rows[0].job_id, rows[0].started_at) == ("idle", None, t0)
        seen = worker_repository.count_alive(s, 20, now=t0 + timedelta(30, seconds=1))
        assert (seen.alive, seen.busy) == (1, 0)


def test_remove_and_prune(session_factory: sessionmaker[Session]) -> None:
    t0 = utcnow()
    with session_factory.begin() as s:
        worker_repository.beat(s, "a:1", host="a", pid=1, state="idle", now=t0)
        worker_repository.beat(s, "b:2", host="b", pid=2, state="idle", now=t0 - timedelta(days=2))
    with session_factory.begin() as s:
        assert worker_repository.remove(s, "a:1") is True
        assert worker_repository.remove(s, "a:1") is False
        assert worker_repository.prune(s, 24 * 3600, now=t0) == 1
    with session_factory() as s:
        assert worker_repository.list_workers(s) == []


def test_state_is_checked(session_factory: sessionmaker[Session]) -> None:
    with session_factory.begin() as s, pytest.raises(IntegrityViolation):
        worker_repository.beat(s, "a:1", host="a", pid=1, state="sleeping")


def test_job_counts_and_oldest_queued(session_factory: sessionmaker[Session]) -> None:
    with session_factory() as s:
        assert job_repository.count_by_status(s) == {
            "queued": 0,
            "running": 0,
            "succeeded": 0,
            "failed": 0,
        }
        assert job_repository.oldest_queued_at(s) is None
    before = utcnow()
    with session_factory.begin() as s:
        job = job_repository.enqueue_learn_job(s, None)
        created = job.created_at
    with session_factory() as s:
        assert job_repository.count_by_status(s)["queued"] == 1
        oldest = job_repository.oldest_queued_at(s)
        assert oldest is not None and oldest.tzinfo is not None
        assert abs((oldest - created).total_seconds()) < 1e-3 and oldest >= before
    with session_factory.begin() as s:
        claimed = job_repository.claim_next_job(s, "w", 30)
        assert claimed is not None
        job_repository.finish_job(s, claimed.id, "w", "succeeded", outcome="nothing_to_learn")
    with session_factory() as s:
        assert job_repository.count_by_status(s)["succeeded"] == 1
        assert job_repository.oldest_queued_at(s) is None
        (row,) = job_repository.finished_learn_jobs_since(s, None)
        assert row[0] == claimed.id and row[2] >= row[1]
        assert job_repository.finished_learn_jobs_since(s, row[2] + timedelta(seconds=1)) == []
        assert job_repository.get_job(s, claimed.id).outcome == "nothing_to_learn"


def test_outcome_only_for_succeeded_jobs(session_factory: sessionmaker[Session]) -> None:
    with session_factory.begin() as s:
        job_repository.enqueue_learn_job(s, None)
        claimed = job_repository.claim_next_job(s, "w", 30)
        assert claimed is not None
        with pytest.raises(IntegrityViolation):
            job_repository.finish_job(s, claimed.id, "w", "failed", outcome="learned")
        with pytest.raises(IntegrityViolation):
            job_repository.finish_job(s, claimed.id, "w", "succeeded", outcome="maybe")
