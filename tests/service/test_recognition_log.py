"""Write-behind recognitions: stored after the answer, found by ``flush``, dropped loudly."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import Engine, event
from sqlalchemy.orm import Session, sessionmaker

from models.views import ViewTriplet
from service.runtime.recognition_log import RecognitionLog
from storage import recognition_repository
from storage.db import make_session_factory
from storage.errors import NotFoundError
from storage.features import decode_features
from tests.storage.builders import IDENTITY, add_one_version
from tests.support.db import migrated_engine, sqlite_url


def triplet(seed: int) -> ViewTriplet:
    rng = np.random.default_rng(seed)
    return ViewTriplet(rng.integers(0, 255, (3, 64, 64), dtype=np.uint8), 64)


@pytest.fixture
def engine(tmp_path: Path) -> Iterator[Engine]:
    with migrated_engine(sqlite_url(tmp_path)) as e:
        yield e


@pytest.fixture
def sessions(engine: Engine) -> sessionmaker[Session]:
    return make_session_factory(engine)


@pytest.fixture
def version(sessions: sessionmaker[Session]) -> int:
    with sessions.begin() as s:
        return add_one_version(s)


def submit(log: RecognitionLog, i: int, version: int) -> str | None:
    return log.submit(
        np.full(8, float(i), np.float32),
        triplet(i),
        label=f"cat{i % 3}",
        confidence=0.5 + i / 1000,
        model_version=version,
        feature_identity=IDENTITY,
    )


def test_flush_makes_every_submitted_row_readable(
    sessions: sessionmaker[Session], version: int
) -> None:
    log = RecognitionLog(sessions, ttl_s=3600, keep=1000)
    try:
        ids = [submit(log, i, version) for i in range(150)]
        assert all(ids) and len(set(ids)) == 150
        assert log.flush(timeout_s=30)
        assert log.pending == 0
        with sessions() as s:
            for i, rid in enumerate(ids):
                assert rid is not None
                rec = recognition_repository.get(s, rid, with_views=True)
                assert rec.label == f"cat{i % 3}" and rec.model_version == version
                assert np.array_equal(decode_features(rec.features, 8), np.full(8, float(i)))
                assert rec.views_png == triplet(i).to_png()
    finally:
        log.close()


def test_close_stores_what_is_queued_then_refuses(
    sessions: sessionmaker[Session], version: int
) -> None:
    log = RecognitionLog(sessions, ttl_s=3600, keep=1000)
    ids = [submit(log, i, version) for i in range(20)]
    log.close()
    with sessions() as s:
        for rid in ids:
            assert rid is not None
            recognition_repository.get(s, rid)
    assert submit(log, 99, version) is None  # closed: nothing is promised that is not kept


def test_full_queue_drops_and_counts_instead_of_blocking_recognize(
    engine: Engine, sessions: sessionmaker[Session], version: int
) -> None:
    gate = threading.Event()

    @event.listens_for(engine, "before_cursor_execute")
    def stall(*_args: object) -> None:
        gate.wait(30)  # the database is "slow" until the test opens the gate

    dropped: list[int] = []
    log = RecognitionLog(
        sessions, ttl_s=3600, keep=1000, max_queue=4, on_drop=lambda: dropped.append(1)
    )
    try:
        ids = [submit(log, i, version) for i in range(30)]
        # The writer holds one batch (<= 4 rows taken off the queue) and 4 more wait queued.
        assert ids.count(None) >= 30 - 8 and len(dropped) == ids.count(None)
        gate.set()
        assert log.flush(timeout_s=30)
        with sessions() as s:
            for rid in ids:
                if rid is not None:
                    recognition_repository.get(s, rid)
    finally:
        gate.set()
        event.remove(engine, "before_cursor_execute", stall)
        log.close()


def test_database_errors_drop_the_batch_and_the_writer_keeps_going(
    engine: Engine, sessions: sessionmaker[Session], version: int
) -> None:
    broken = threading.Event()
    broken.set()

    @event.listens_for(engine, "before_cursor_execute")
    def fail(_conn: object, _cursor: object, statement: str, *_args: object) -> None:
        if broken.is_set() and statement.lstrip().upper().startswith("INSERT"):
            raise RuntimeError("disk on fire")

    dropped: list[int] = []
    log = RecognitionLog(sessions, ttl_s=3600, keep=1000, on_drop=lambda: dropped.append(1))
    try:
        lost = submit(log, 1, version)
        assert log.flush(timeout_s=30)
        assert dropped == [1] and not log.healthy
        # While failing, each row is stored synchronously: no id unless it was kept.
        assert submit(log, 2, version) is None and len(dropped) == 2
        broken.clear()
        kept = submit(log, 3, version)
        assert kept is not None and log.healthy  # stored synchronously; write-behind again
        behind = submit(log, 4, version)
        assert log.flush(timeout_s=30)
        with sessions() as s:
            for rid in (kept, behind):
                assert rid is not None
                recognition_repository.get(s, rid)
            with pytest.raises(NotFoundError):
                recognition_repository.get(s, str(lost))
    finally:
        event.remove(engine, "before_cursor_execute", fail)
        log.close()


def test_without_write_behind_each_row_is_stored_before_submit_returns(
    engine: Engine, sessions: sessionmaker[Session], version: int
) -> None:
    log = RecognitionLog(sessions, ttl_s=3600, keep=1000, write_behind=False)
    try:
        rid = submit(log, 1, version)
        assert rid is not None and log.pending == 0
        with sessions() as s:
            recognition_repository.get(s, rid)  # no flush needed

        @event.listens_for(engine, "before_cursor_execute")
        def fail(_conn: object, _cursor: object, statement: str, *_args: object) -> None:
            if statement.lstrip().upper().startswith("INSERT"):
                raise RuntimeError("disk on fire")

        try:
            assert submit(log, 2, version) is None  # not kept: no id (the caller may refuse)
        finally:
            event.remove(engine, "before_cursor_execute", fail)
    finally:
        log.close()
