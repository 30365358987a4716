"""Idempotency records: replay for the same body, conflict for a different one."""

from __future__ import annotations

import threading
import time
from datetime import UTC, datetime, timedelta

import pytest
from sqlalchemy.orm import Session, sessionmaker

from storage import idempotency_repository
from storage.errors import ConflictError, DuplicateRequestError

HASH_A = "a" * 64
HASH_B = "b" * 64


def test_save_then_get_replays_the_response(session_factory: sessionmaker[Session]) -> None:
    with session_factory.begin() as session:
        assert idempotency_repository.get(session, "key-1", "teach") is None
        idempotency_repository.save(session, "key-1", "teach", HASH_A, {"job_id": "j1"}, 202)
    with session_factory() as session:
        record = idempotency_repository.get(session, "key-1", "teach", HASH_A)
        assert record is not None
        assert (record.response, record.status_code) == ({"job_id": "j1"}, 202)
        assert record.created_at.tzinfo is not None
        # Keys are scoped: the same key for another operation is a different record.
        assert idempotency_repository.get(session, "key-1", "correct") is None


def test_reused_key_with_a_different_body_conflicts(
    session_factory: sessionmaker[Session],
) -> None:
    with session_factory.begin() as session:
        idempotency_repository.save(session, "key-1", "teach", HASH_A, {"ok": True}, 202)
    with session_factory() as session:
        with pytest.raises(ConflictError):
            idempotency_repository.get(session, "key-1", "teach", HASH_B)
        with pytest.raises(ConflictError):
            idempotency_repository.save(session, "key-1", "teach", HASH_B, {"ok": False}, 202)


def test_duplicate_save_hands_back_the_first_response(
    session_factory: sessionmaker[Session],
) -> None:
    with session_factory.begin() as session:
        idempotency_repository.save(session, "key-1", "teach", HASH_A, {"job_id": "j1"}, 202)
    with session_factory() as session, pytest.raises(DuplicateRequestError) as caught:
        idempotency_repository.save(session, "key-1", "teach", HASH_A, {"job_id": "j2"}, 202)
    assert (caught.value.response, caught.value.status_code) == ({"job_id": "j1"}, 202)


def test_same_key_in_another_scope_is_independent(session_factory: sessionmaker[Session]) -> None:
    with session_factory.begin() as session:
        idempotency_repository.save(session, "key-1", "teach", HASH_A, {"a": 1}, 202)
        idempotency_repository.save(session, "key-1", "correct", HASH_B, {"b": 2}, 201)
    with session_factory() as session:
        correct = idempotency_repository.get(session, "key-1", "correct", HASH_B)
        assert correct is not None and correct.response == {"b": 2}


def test_prune_drops_old_records(session_factory: sessionmaker[Session]) -> None:
    with session_factory.begin() as session:
        idempotency_repository.save(session, "old", "teach", HASH_A, {}, 202)
        idempotency_repository.save(session, "new", "teach", HASH_A, {}, 202)
        old = idempotency_repository.get(session, "old", "teach")
        assert old is not None
        old.created_at = datetime.now(UTC) - timedelta(days=2)
    with session_factory.begin() as session:
        assert idempotency_repository.prune(session, timedelta(days=1)) == 1
    with session_factory() as session:
        assert idempotency_repository.get(session, "old", "teach") is None
        assert idempotency_repository.get(session, "new", "teach") is not None


def test_concurrent_duplicate_is_told_to_replay(session_factory: sessionmaker[Session]) -> None:
    # Two requests with the same key and body: the second saves while the first's record is
    # flushed but uncommitted. It must learn the first's response, not store its own.
    saved = threading.Event()
    outcome: list[BaseException] = []

    def second() -> None:
        saved.wait(timeout=10)
        try:
            with session_factory.begin() as session:
                idempotency_repository.save(session, "k", "teach", HASH_A, {"job_id": "j2"}, 202)
        except BaseException as exc:
            outcome.append(exc)

    thread = threading.Thread(target=second)
    thread.start()
    with session_factory.begin() as session:
        idempotency_repository.save(session, "k", "teach", HASH_A, {"job_id": "j1"}, 202)
        saved.set()
        time.sleep(0.3)
    thread.join(timeout=30)
    assert len(outcome) == 1 and isinstance(outcome[0], DuplicateRequestError)
    assert outcome[0].response == {"job_id": "j1"}
    with session_factory() as session:
        record = idempotency_repository.get(session, "k", "teach")
        assert record is not None and record.response == {"job_id": "j1"}
