"""Engine configuration, session factories and the connectivity check."""

from __future__ import annotations

import sqlite3
import threading
import time
from datetime import UTC, datetime, timedelta, timezone
from pathlib import Path

import pytest
from sqlalchemy import Engine, text
from sqlalchemy.exc import DBAPIError, IntegrityError, StatementError
from sqlalchemy.orm import Session, sessionmaker

from storage import category_repository
from storage.db import (
    check_connection,
    copy_sqlite_file,
    make_engine,
    make_session_factory,
    normalise_url,
)
from storage.errors import IntegrityViolation, StorageUnavailableError
from storage.tables import Category, Example
from tests.support.db import migrated_engine, sqlite_url


def test_sqlite_engine_creates_parent_dir_and_sets_pragmas(tmp_path: Path) -> None:
    path = tmp_path / "nested" / "dir" / "den3d.db"
    engine = make_engine(f"sqlite:///{path}")
    try:
        with engine.connect() as connection:
            assert connection.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
            assert connection.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
            assert connection.exec_driver_sql("PRAGMA busy_timeout").scalar() == 5000
        assert path.exists()
    finally:
        engine.dispose()


def test_switching_a_new_file_to_wal_waits_for_a_writer_instead_of_failing(
    tmp_path: Path,
) -> None:
    # SQLite answers "database is locked" at once, without calling the busy handler, when a
    # connection switches a rollback-journal file to WAL while another holds the write lock:
    # several processes opening a brand-new database together hit that. The switch retries
    # within the busy timeout instead.
    path = tmp_path / "den3d.db"
    holder = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
    holder.execute("CREATE TABLE t (i INTEGER)")
    holder.execute("BEGIN IMMEDIATE")
    holder.execute("INSERT INTO t VALUES (1)")
    releaser = threading.Timer(0.3, holder.commit)
    releaser.start()
    engine = make_engine(f"sqlite:///{path}", sqlite_busy_timeout_ms=5000)
    try:
        started = time.monotonic()
        with engine.connect() as connection:
            assert connection.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert time.monotonic() - started >= 0.2  # it did wait for the holder
    finally:
        releaser.join()
        engine.dispose()
        holder.close()


def test_switching_to_wal_gives_up_when_the_busy_timeout_is_spent(tmp_path: Path) -> None:
    path = tmp_path / "den3d.db"
    holder = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
    holder.execute("CREATE TABLE t (i INTEGER)")
    holder.execute("BEGIN IMMEDIATE")
    holder.execute("INSERT INTO t VALUES (1)")
    engine = make_engine(f"sqlite:///{path}", sqlite_busy_timeout_ms=100)
    try:
        with pytest.raises(StorageUnavailableError, match="locked"), engine.connect():
            pass
    finally:
        engine.dispose()
        holder.close()


def test_postgres_urls_get_the_psycopg_driver() -> None:
    assert normalise_url("postgresql://u@h/db").drivername == "postgresql+psycopg"
    assert normalise_url("postgres://u@h/db").drivername == "postgresql+psycopg"
    assert normalise_url("sqlite:///x.db").drivername == "sqlite"


def test_check_connection_passes_on_a_live_database(engine: Engine) -> None:
    check_connection(engine)


def test_check_connection_raises_storage_unavailable() -> None:
    # Port 1 on localhost refuses connections at once.
    engine = make_engine("postgresql+psycopg://postgres@127.0.0.1:1/nothing")
    try:
        with pytest.raises(StorageUnavailableError):
            check_connection(engine)
    finally:
        engine.dispose()


def test_check_connection_raises_for_unopenable_sqlite_file(tmp_path: Path) -> None:
    # A directory where the database file should be: SQLite cannot open it.
    (tmp_path / "den3d.db").mkdir()
    engine = make_engine(f"sqlite:///{tmp_path / 'den3d.db'}")
    try:
        with pytest.raises(StorageUnavailableError):
            check_connection(engine)
    finally:
        engine.dispose()


def test_foreign_keys_are_enforced(session_factory: sessionmaker[Session]) -> None:
    with pytest.raises(IntegrityError), session_factory.begin() as session:
        session.add(
            Example(
                category_id=12345,
                source="teach",
                features=b"\0" * 8,
                feature_dim=2,
                feature_identity="x",
            )
        )


def test_datetimes_come_back_timezone_aware_utc(session_factory: sessionmaker[Session]) -> None:
    plus_two = timezone(timedelta(hours=2))
    local = datetime(2024, 5, 1, 12, 0, tzinfo=plus_two)
    with session_factory.begin() as session:
        session.add(Category(name="mug", created_at=local))
    with session_factory() as session:
        stored = category_repository.get_by_name(session, "mug")
        assert stored is not None
        assert stored.created_at.tzinfo is not None
        assert stored.created_at.utcoffset() == timedelta(0)
        assert stored.created_at == datetime(2024, 5, 1, 10, 0, tzinfo=UTC)


def test_naive_datetimes_are_refused(session_factory: sessionmaker[Session]) -> None:
    with pytest.raises(StatementError) as caught, session_factory.begin() as session:
        session.add(Category(name="mug", created_at=datetime(2024, 5, 1, 12, 0)))
        session.flush()
    assert isinstance(caught.value.orig, IntegrityViolation)


def test_read_only_factory_reads_but_cannot_write_on_postgres(
    engine: Engine, session_factory: sessionmaker[Session]
) -> None:
    with session_factory.begin() as session:
        category_repository.get_or_create(session, "mug")
    read_only = make_session_factory(engine, read_only=True)
    with read_only() as session:
        assert category_repository.get_by_name(session, "mug") is not None
    if engine.dialect.name == "postgresql":
        with pytest.raises(DBAPIError), read_only.begin() as session:
            session.execute(text("INSERT INTO categories (name, created_at) VALUES ('x', now())"))


def test_read_only_sqlite_session_does_not_block_a_writer(tmp_path: Path) -> None:
    with migrated_engine(sqlite_url(tmp_path)) as engine:
        _reader_then_writer(engine)


def _reader_then_writer(engine: Engine) -> None:
    session_factory = make_session_factory(engine)
    read_only = make_session_factory(engine, read_only=True)
    with read_only() as reader:
        assert category_repository.get_by_name(reader, "mug") is None
        # A reader transaction is open; a writer still commits at once thanks to WAL + DEFERRED.
        with session_factory.begin() as writer:
            category_repository.get_or_create(writer, "mug")
    with read_only() as reader:
        assert category_repository.get_by_name(reader, "mug") is not None


def test_sqlite_lock_timeout_is_storage_unavailable(tmp_path: Path) -> None:
    url = sqlite_url(tmp_path)
    with migrated_engine(url):
        pass
    engine = make_engine(url, sqlite_busy_timeout_ms=100)
    try:
        factory = make_session_factory(engine)
        with factory.begin() as holder:
            category_repository.get_or_create(holder, "mug")  # holds the write lock
            with pytest.raises(StorageUnavailableError), factory.begin() as blocked:
                category_repository.get_or_create(blocked, "cup")
    finally:
        engine.dispose()


def test_unreachable_postgres_fails_from_a_repository_call_too() -> None:
    engine = make_engine("postgresql+psycopg://postgres@127.0.0.1:1/nothing")
    try:
        with pytest.raises(StorageUnavailableError), make_session_factory(engine)() as session:
            category_repository.get_by_name(session, "mug")
    finally:
        engine.dispose()


def test_a_sqlite_database_in_use_copies_consistently(tmp_path: Path) -> None:
    # bench scale --keep-database copies the server's file while the server still runs.
    with migrated_engine(sqlite_url(tmp_path, "live.db")) as engine:
        sessions = make_session_factory(engine)
        with sessions.begin() as session:
            category_repository.get_or_create(session, "mug")
        with sessions() as reader:  # an open connection (WAL) during the copy
            reader.execute(text("SELECT 1"))
            copy_sqlite_file(tmp_path / "live.db", tmp_path / "kept" / "copy.db")
    kept = sqlite_url(tmp_path / "kept", "copy.db")
    with migrated_engine(kept) as copy, make_session_factory(copy)() as session:
        assert category_repository.list_names(session) == ["mug"]
