"""Entry point of a spawned worker process in the claim race test.

Kept apart from the test module so a spawned child imports only what it needs.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

from storage import job_repository
from storage.db import make_engine, make_session_factory

LEASE_SECONDS = 30.0


def claim_until_empty(url: str, worker: str, ready: Any, out: Any) -> None:
    """Wait at ``ready`` (a barrier), claim jobs until none is left, put the ids on ``out``."""
    engine = make_engine(url)
    try:
        session_factory = make_session_factory(engine)
        got: list[str] = []
        ready.wait()
        while True:
            with session_factory.begin() as session:
                job = job_repository.claim_next_job(
                    session, worker, LEASE_SECONDS, now=datetime.now(UTC)
                )
            if job is None:
                break
            got.append(job.id)
        out.put(got)
    finally:
        engine.dispose()
