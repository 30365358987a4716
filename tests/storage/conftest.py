"""Fixtures: every storage test runs once on SQLite (temp file) and once on PostgreSQL.

A fresh database per test keeps tests independent; see :mod:`tests.db_helpers`.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker

from storage.db import make_session_factory
from tests.db_helpers import (
    BACKENDS,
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


@pytest.fixture
def engine(database_url: str) -> Iterator[Engine]:
    """An engine on a fresh database migrated to head."""
    with migrated_engine(database_url) as migrated:
        yield migrated


@pytest.fixture
def session_factory(engine: Engine) -> sessionmaker[Session]:
    """The service's default (read-write) session factory on :func:`engine`."""
    return make_session_factory(engine)
