"""The learning worker runs learn jobs only: a stored job of a retired kind is failed, not run."""

from __future__ import annotations

from sqlalchemy import select

from service.learning.worker import LearningWorker
from service.settings import Settings
from storage.db import make_engine, make_session_factory, run_migrations
from storage.tables import Job


def test_a_stored_reembed_job_is_failed_with_a_clear_error(database_url: str) -> None:
    engine = make_engine(database_url)
    run_migrations(engine)
    sessions = make_session_factory(engine)
    try:
        with sessions.begin() as session:
            session.add(Job(kind="reembed", status="queued"))
        worker = LearningWorker(
            Settings(database_url=database_url, api_keys=""),
            sessions,
            feature_identity="test-identity",
            feature_dim=8,
            worker_id="kinds-test",
        )
        assert worker.run_once() is False  # nothing it runs: the row was not claimed
        with sessions() as session:
            job = session.scalars(select(Job)).one()
        assert (job.status, job.attempts, job.worker_id) == ("failed", 0, None)
        assert "den3d reembed" in (job.error or "")
    finally:
        engine.dispose()
