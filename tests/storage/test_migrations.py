"""The hand-written migrations build exactly the schema ``storage.tables`` describes."""

from __future__ import annotations

import threading

from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Engine, inspect, text

from storage.db import alembic_config, make_engine, run_migrations
from storage.tables import Base


def _schema_diffs(engine: Engine) -> list[object]:
    with engine.connect() as connection:
        context = MigrationContext.configure(
            connection, opts={"compare_type": True, "compare_server_default": True}
        )
        return list(compare_metadata(context, Base.metadata))


def _current_revision(engine: Engine) -> str | None:
    with engine.connect() as connection:
        return MigrationContext.configure(connection).get_current_revision()


def test_migrated_schema_matches_orm_metadata(engine: Engine) -> None:
    assert _schema_diffs(engine) == []
    head = ScriptDirectory.from_config(alembic_config()).get_current_head()
    assert _current_revision(engine) == head


def test_run_migrations_twice_is_a_no_op(engine: Engine) -> None:
    run_migrations(engine)
    assert _schema_diffs(engine) == []


def test_run_migrations_accepts_a_url(database_url: str) -> None:
    run_migrations(database_url)
    engine = make_engine(database_url)
    try:
        assert "examples" in inspect(engine).get_table_names()
        assert _schema_diffs(engine) == []
    finally:
        engine.dispose()


def test_downgrade_to_base_and_upgrade_again(engine: Engine) -> None:
    config = alembic_config()
    with engine.begin() as connection:
        config.attributes["connection"] = connection
        command.downgrade(config, "base")
    assert set(inspect(engine).get_table_names()) <= {"alembic_version"}
    run_migrations(engine)
    assert _schema_diffs(engine) == []


def test_concurrent_start_ups_migrate_once(database_url: str) -> None:
    # Four "processes" starting at once against an empty database: all must succeed and the
    # schema must be built exactly once (one alembic_version row, no duplicate-table errors).
    errors: list[BaseException] = []
    barrier = threading.Barrier(4)

    def start_up() -> None:
        engine = make_engine(database_url)
        try:
            barrier.wait()
            run_migrations(engine)
        except BaseException as exc:
            errors.append(exc)
        finally:
            engine.dispose()

    threads = [threading.Thread(target=start_up) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert errors == []
    engine = make_engine(database_url)
    try:
        with engine.connect() as connection:
            rows = connection.execute(text("SELECT version_num FROM alembic_version")).all()
        assert len(rows) == 1
        assert _schema_diffs(engine) == []
    finally:
        engine.dispose()
