"""Fixtures: every storage test runs once on SQLite (temp file) and once on PostgreSQL.

A fresh database per test keeps tests independent; see :mod:`tests.support.db`.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy import Engine
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session, sessionmaker

from storage.db import make_engine, make_session_factory
from tests.support.db import (
    BACKENDS,
    create_migrated_pg_template,
    drop_pg_database,
    migrated_engine,
    pg_admin_url,
    pg_required,
    pg_unavailable_reason,
    temporary_database_url,
)


@pytest.fixture(params=BACKENDS)
def backend(request: pytest.FixtureRequest) -> str:
    """``"sqlite"`` or ``"postgresql"``; PostgreSQL skips loudly when unreachable."""
    name: str = request.param
    if name == "postgresql":
        reason = pg_unavailable_reason(pg_admin_url())
        if reason is not None:
            if pg_required():
                pytest.fail(reason)
            pytest.skip(reason)
    return name


@pytest.fixture
def database_url(backend: str, tmp_path: Path) -> Iterator[str]:
    """URL of a fresh, empty database (no tables yet)."""
    with temporary_database_url(backend, tmp_path) as url:
        yield url


@pytest.fixture(scope="session")
def pg_migrated_template() -> Iterator[str]:
    """Name of a PostgreSQL database at Alembic head, copied for each test (session-wide)."""
    url = create_migrated_pg_template(pg_admin_url())
    try:
        yield str(make_url(url).database)
    finally:
        drop_pg_database(url)


@pytest.fixture
def engine(backend: str, tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[Engine]:
    """An engine on a fresh database migrated to head (its own database, not ``database_url``)."""
    if backend == "postgresql":
        # Requested lazily so a SQLite-only run never touches PostgreSQL.
        template: str = request.getfixturevalue("pg_migrated_template")
        with temporary_database_url(backend, tmp_path, pg_template=template) as url:
            migrated = make_engine(url)
            yield migrated
            migrated.dispose()
        return
    with temporary_database_url(backend, tmp_path) as url, migrated_engine(url) as migrated:
        yield migrated


@pytest.fixture
def session_factory(engine: Engine) -> sessionmaker[Session]:
    """The service's default (read-write) session factory on :func:`engine`."""
    return make_session_factory(engine)


@pytest.fixture
def engine_url(engine: Engine) -> str:
    """The URL of :func:`engine`'s database, password included (for child processes)."""
    return engine.url.render_as_string(hide_password=False)
