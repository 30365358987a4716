"""Throw-away databases for tests, as plain functions any test package can import.

``tests/storage/conftest.py`` wraps these in fixtures; service tests can do the same::

    from tests.support.db import temporary_database_url, migrated_engine

PostgreSQL: each call creates a fresh database (``den3d_test_<uuid8>``) through an AUTOCOMMIT
connection to the admin URL and drops it afterwards. The admin URL defaults to the local test
server and can be overridden with ``DEN3D_TEST_PG_URL``.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from functools import cache
from pathlib import Path

from sqlalchemy import Engine, create_engine, text
from sqlalchemy.engine import make_url

from storage.db import make_engine, normalise_url, run_migrations

#: Environment variable overriding :data:`DEFAULT_PG_ADMIN_URL`.
PG_URL_ENV = "DEN3D_TEST_PG_URL"

#: Set to 1 (e.g. in CI) to fail instead of skipping when PostgreSQL is unreachable.
REQUIRE_PG_ENV = "DEN3D_TEST_REQUIRE_PG"

#: A database we may connect to in order to create and drop per-test databases.
DEFAULT_PG_ADMIN_URL = "postgresql+psycopg://postgres@127.0.0.1:5432/test"

#: The two engines every storage test runs on.
BACKENDS = ("sqlite", "postgresql")


def pg_admin_url() -> str:
    """The PostgreSQL URL used to create and drop test databases."""
    url = os.environ.get(PG_URL_ENV) or DEFAULT_PG_ADMIN_URL
    return normalise_url(url).render_as_string(hide_password=False)


def pg_required() -> bool:
    """Whether an unreachable PostgreSQL must fail the run rather than skip."""
    return os.environ.get(REQUIRE_PG_ENV, "").strip().lower() in ("1", "true", "yes")


@cache
def pg_unavailable_reason(admin_url: str) -> str | None:
    """``None`` if ``admin_url`` accepts connections, else a loud explanation (probed once)."""
    engine = create_engine(admin_url, connect_args={"connect_timeout": 3})
    try:
        with engine.connect() as connection:
            connection.execute(text("SELECT 1"))
    except Exception as exc:
        shown = make_url(admin_url).render_as_string(hide_password=True)
        return (
            f"POSTGRESQL UNREACHABLE at {shown} ({type(exc).__name__}: {exc}); the PostgreSQL "
            f"half of the storage tests did NOT run. Start PostgreSQL or set {PG_URL_ENV}; "
            f"set {REQUIRE_PG_ENV}=1 to make this a failure."
        )
    finally:
        engine.dispose()
    return None


def sqlite_url(directory: Path, name: str = "den3d.db") -> str:
    """A SQLite URL for a database file in ``directory`` (created on first connect)."""
    return f"sqlite:///{(directory / name).resolve()}"


def create_pg_database(
    admin_url: str | None = None, prefix: str = "den3d_test", template: str | None = None
) -> str:
    """Create a PostgreSQL database (empty, or a copy of database ``template``); return its URL.

    Copying a migrated template is several times faster than migrating each test database.
    """
    admin = make_url(admin_url or pg_admin_url())
    name = f"{prefix}_{uuid.uuid4().hex[:8]}"
    copy = f' TEMPLATE "{template}"' if template else ""
    engine = create_engine(admin, isolation_level="AUTOCOMMIT")
    try:
        with engine.connect() as connection:
            connection.execute(text(f'CREATE DATABASE "{name}"{copy}'))
    finally:
        engine.dispose()
    return admin.set(database=name).render_as_string(hide_password=False)


def create_migrated_pg_template(admin_url: str | None = None) -> str:
    """Create a database migrated to head, to copy with ``create_pg_database(template=...)``.

    Returns its URL; drop it with :func:`drop_pg_database` when the test session ends.
    """
    url = create_pg_database(admin_url, prefix="den3d_template")
    engine = make_engine(url)
    try:
        run_migrations(engine)
    finally:
        # CREATE DATABASE ... TEMPLATE refuses while anyone is connected to the template.
        engine.dispose()
    return url


def drop_pg_database(database_url: str, admin_url: str | None = None) -> None:
    """Terminate every connection to the database of ``database_url`` and drop it."""
    name = make_url(database_url).database
    engine = create_engine(admin_url or pg_admin_url(), isolation_level="AUTOCOMMIT")
    try:
        with engine.connect() as connection:
            connection.execute(
                text(
                    "SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                    "WHERE datname = :name AND pid <> pg_backend_pid()"
                ),
                {"name": name},
            )
            connection.execute(text(f'DROP DATABASE IF EXISTS "{name}"'))
    finally:
        engine.dispose()


@contextmanager
def temporary_database_url(
    backend: str, directory: Path, *, pg_template: str | None = None
) -> Iterator[str]:
    """Yield the URL of a fresh database of ``backend`` ("sqlite" or "postgresql").

    SQLite lives in a file under ``directory``; PostgreSQL gets its own database, dropped on
    exit, empty or copied from the database named ``pg_template``. Raises
    :class:`RuntimeError` with :func:`pg_unavailable_reason` if PostgreSQL is down.
    """
    if backend == "sqlite":
        yield sqlite_url(directory)
        return
    if backend != "postgresql":
        raise ValueError(f"unknown backend {backend!r}")
    admin = pg_admin_url()
    reason = pg_unavailable_reason(admin)
    if reason is not None:
        raise RuntimeError(reason)
    url = create_pg_database(admin, template=pg_template)
    try:
        yield url
    finally:
        drop_pg_database(url, admin)


@contextmanager
def migrated_engine(url: str) -> Iterator[Engine]:
    """Yield an engine for ``url`` with the schema at Alembic head; disposed on exit."""
    engine = make_engine(url)
    try:
        run_migrations(engine)
        yield engine
    finally:
        engine.dispose()
