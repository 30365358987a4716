"""Engines, sessions and migrations for SQLite and PostgreSQL.

SQLite is the default engine, so it is configured to behave like a real transactional database:

* ``journal_mode=WAL`` lets readers run while one writer writes (the switch of a new file is
  retried within the busy timeout: SQLite fails it at once when another opener holds a lock);
* ``foreign_keys=ON`` because SQLite ignores foreign keys otherwise;
* ``busy_timeout`` makes a writer wait for the lock instead of failing at once;
* the ``sqlite3`` module's own transaction handling is switched off and SQLAlchemy emits
  ``BEGIN`` itself (the recipe in SQLAlchemy's SQLite docs): without it SELECTs run outside the
  transaction and SAVEPOINTs do not work.

Sessions from :func:`make_session_factory` begin with ``BEGIN IMMEDIATE`` on SQLite, i.e. they
take the single write lock up front. A unit of work that reads and then writes therefore never
fails half-way with ``SQLITE_BUSY`` (a WAL snapshot cannot be upgraded to a writer once another
connection has written), and a job claim is exactly-once. Read-only factories begin ``DEFERRED``
and run concurrently with the writer.

The statements below (``SELECT 1``, advisory locks) are connection plumbing rather than domain
queries, which is why they live here and not in a ``*_repository.py`` module.
"""

from __future__ import annotations

import re
import sqlite3
import time
from pathlib import Path
from typing import Any, cast

from alembic import command
from alembic.config import Config
from sqlalchemy import Connection, CursorResult, Engine, create_engine, event, inspect, text
from sqlalchemy.engine import URL, ExceptionContext, make_url
from sqlalchemy.exc import ArgumentError, OperationalError, SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from storage.errors import (
    DatabaseMissingError,
    DatabaseNotCreatedError,
    StorageBusyError,
    StorageUnavailableError,
)

#: Execution option read by the SQLite ``begin`` hook: "IMMEDIATE" or "DEFERRED".
SQLITE_BEGIN_OPTION = "den3d_sqlite_begin"

#: Pass as ``session.connection(execution_options=DEFERRED_BEGIN)`` as the first statement of a
#: read-only unit of work: on SQLite it then takes no write lock (ignored on PostgreSQL).
DEFERRED_BEGIN = {SQLITE_BEGIN_OPTION: "DEFERRED"}

#: How long a SQLite writer waits for the lock before giving up (milliseconds).
SQLITE_BUSY_TIMEOUT_MS = 5_000

#: Seconds a PostgreSQL connection attempt may take before we call the database unavailable.
PG_CONNECT_TIMEOUT_S = 5

#: Key of the PostgreSQL advisory lock that serialises concurrent ``run_migrations`` calls
#: (an arbitrary constant: "den3d" in ASCII).
MIGRATION_LOCK_KEY = 0x64656E3364

_PACKAGE_DIR = Path(__file__).resolve().parent
MIGRATIONS_DIR = _PACKAGE_DIR / "migrations"
#: For the command line: ``alembic -c <ALEMBIC_INI> upgrade head``.
ALEMBIC_INI = _PACKAGE_DIR / "alembic.ini"


def normalise_url(url: str | URL) -> URL:
    """Parse ``url``; a bare ``postgresql://`` / ``postgres://`` URL gets the psycopg 3 driver.

    psycopg 3 is the only PostgreSQL driver we install, and SQLAlchemy's default would be psycopg2.
    """
    parsed = make_url(url) if isinstance(url, str) else url
    if parsed.drivername in ("postgresql", "postgres"):
        parsed = parsed.set(drivername="postgresql+psycopg")
    return parsed


def masked_url(url: str | URL) -> str:
    """``url`` as it may be printed or logged: its password replaced by ``***``.

    A string that does not parse as a URL is never repeated (it may hold a password).
    """
    try:
        return normalise_url(url).render_as_string(hide_password=True)
    except ArgumentError:
        return "(not a database URL)"


def _is_sqlite_memory(url: URL) -> bool:
    database = url.database or ""
    return database in ("", ":memory:") or "mode=memory" in str(url)


def make_engine(
    url: str | URL,
    *,
    echo: bool = False,
    sqlite_busy_timeout_ms: int = SQLITE_BUSY_TIMEOUT_MS,
    **kwargs: Any,
) -> Engine:
    """Create an engine for a SQLite or PostgreSQL URL with den3d's connection settings.

    For a SQLite file URL the parent directory is created. Extra ``kwargs`` go to
    :func:`sqlalchemy.create_engine`. On either engine, a lost or refused connection (and on
    SQLite a write lock not obtained within the busy timeout) surfaces from any statement as
    :class:`StorageUnavailableError`, so callers can answer "try again later".
    """
    parsed = normalise_url(url)
    backend = parsed.get_backend_name()
    if backend == "sqlite":
        engine = _make_sqlite_engine(parsed, echo, sqlite_busy_timeout_ms, **kwargs)
    elif backend == "postgresql":
        connect_args = dict(kwargs.pop("connect_args", {}))
        if "connect_timeout" not in parsed.query:
            connect_args.setdefault("connect_timeout", PG_CONNECT_TIMEOUT_S)
        # pre_ping: a restarted PostgreSQL leaves dead pooled connections behind.
        kwargs.setdefault("pool_pre_ping", True)
        engine = create_engine(parsed, echo=echo, connect_args=connect_args, **kwargs)
    else:
        shown = parsed.render_as_string(hide_password=True)
        raise ValueError(f"unsupported database URL {shown!r}")
    event.listen(engine, "handle_error", _translate_unavailable)
    return engine


#: SQLite messages that mean "retry later" rather than "your statement is wrong".
_SQLITE_UNAVAILABLE = ("database is locked", "unable to open database file", "disk i/o error")
#: PostgreSQL's refusal of a connection to a database that was never created (libpq gives a
#: failed connection no SQLSTATE, so the server's message is what tells it apart).
_PG_NO_DATABASE = re.compile(r'database "(?P<name>[^"]+)" does not exist')


def createdb_command(url: URL, name: str) -> str:
    """The ``createdb`` command line that makes the PostgreSQL database ``url`` names."""
    parts = ["createdb"]
    if url.host:
        parts += ["-h", url.host]
    if url.port:
        parts += ["-p", str(url.port)]
    if url.username:
        parts += ["-U", url.username]
    return " ".join([*parts, name])


def _missing_database(url: URL, original: BaseException) -> DatabaseNotCreatedError | None:
    found = _PG_NO_DATABASE.search(str(original))
    if url.get_backend_name() != "postgresql" or found is None:
        return None
    shown = url.render_as_string(hide_password=True)
    return DatabaseNotCreatedError(
        f"database {shown} does not exist: create it with `{createdb_command(url, found['name'])}`"
        " (den3d creates its tables, not the PostgreSQL database)"
    )


def _translate_unavailable(context: ExceptionContext) -> BaseException | None:
    # Replacing the exception here covers every statement and every connect, so repositories
    # need no try/except of their own for an unreachable or locked database.
    original = context.original_exception
    unavailable = context.is_disconnect or (
        isinstance(context.sqlalchemy_exception, OperationalError)
        and (
            context.connection is None  # failed while connecting
            or any(text_ in str(original).lower() for text_ in _SQLITE_UNAVAILABLE)
        )
    )
    if not unavailable:
        return None
    missing = _missing_database(context.engine.url, original) if context.engine else None
    if missing is not None:
        missing.__cause__ = context.sqlalchemy_exception or original
        return missing
    url = context.engine.url.render_as_string(hide_password=True) if context.engine else "?"
    busy = "database is locked" in str(original).lower()
    cls = StorageBusyError if busy else StorageUnavailableError
    error = cls(f"database {url} is {'busy' if busy else 'unavailable'}: {original}")
    error.__cause__ = context.sqlalchemy_exception or original
    return error


def _switch_to_wal(cursor: Any, busy_timeout_ms: int) -> None:
    """``PRAGMA journal_mode=WAL``, retried until the busy timeout is spent.

    Switching a new database to WAL needs an exclusive lock, and SQLite does not call the busy
    handler for that lock when another connection is switching at the same moment: it fails at
    once with "database is locked". Several processes opening a brand-new file together (the
    first start-up of a fleet) hit exactly that, so the switch waits here instead. A database
    already in WAL (the mode is stored in the file) answers at once without a lock.
    """
    deadline = time.monotonic() + busy_timeout_ms / 1000.0
    delay = 0.005
    while True:
        try:
            cursor.execute("PRAGMA journal_mode=WAL")
            return
        except sqlite3.OperationalError as exc:
            if "locked" not in str(exc).lower() or time.monotonic() + delay > deadline:
                raise
        time.sleep(delay)
        delay = min(delay * 2, 0.1)


def _make_sqlite_engine(url: URL, echo: bool, busy_timeout_ms: int, **kwargs: Any) -> Engine:
    memory = _is_sqlite_memory(url)
    if not memory and url.database and not url.database.startswith("file:"):
        Path(url.database).expanduser().parent.mkdir(parents=True, exist_ok=True)
    engine = create_engine(url, echo=echo, **kwargs)

    @event.listens_for(engine, "connect")
    def _configure(dbapi_connection: Any, connection_record: Any) -> None:
        # Hand transaction control to SQLAlchemy (see module docstring).
        dbapi_connection.isolation_level = None
        cursor = dbapi_connection.cursor()
        try:
            # First, so that switching to WAL also waits for a concurrent opener.
            cursor.execute(f"PRAGMA busy_timeout={int(busy_timeout_ms)}")
            if not memory:
                _switch_to_wal(cursor, busy_timeout_ms)
                # NORMAL is durable across application crashes in WAL mode and much faster.
                cursor.execute("PRAGMA synchronous=NORMAL")
            cursor.execute("PRAGMA foreign_keys=ON")
        finally:
            cursor.close()

    @event.listens_for(engine, "begin")
    def _begin(conn: Connection) -> None:
        mode = conn.get_execution_options().get(SQLITE_BEGIN_OPTION, "IMMEDIATE")
        conn.exec_driver_sql("BEGIN IMMEDIATE" if mode == "IMMEDIATE" else "BEGIN DEFERRED")

    return engine


def make_session_factory(engine: Engine, *, read_only: bool = False) -> sessionmaker[Session]:
    """Return a session factory bound to ``engine``.

    ``expire_on_commit=False`` so objects returned from a committed unit of work can still be
    read to build a response without a second round trip. With ``read_only=True`` SQLite
    sessions begin DEFERRED (no write lock, concurrent with the writer) and PostgreSQL
    transactions are ``READ ONLY``.
    """
    bind = engine
    if read_only:
        if engine.dialect.name == "sqlite":
            bind = engine.execution_options(**DEFERRED_BEGIN)
        elif engine.dialect.name == "postgresql":
            bind = engine.execution_options(postgresql_readonly=True)
    return sessionmaker(bind=bind, expire_on_commit=False)


def rowcount(result: object) -> int:
    """Rows an UPDATE or DELETE matched: ``Session.execute()`` is typed as ``Result``, but for
    those statements it returns a ``CursorResult``."""
    return cast(CursorResult[Any], result).rowcount


def alembic_config(url: str | URL | None = None) -> Config:
    """An Alembic config pointing at the migrations shipped inside this package.

    Built in code rather than read from ``alembic.ini`` (which serves the ``alembic`` command
    line) so that running migrations never touches ``sys.path`` or logging configuration.
    """
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    if url is not None:
        rendered = normalise_url(url).render_as_string(hide_password=False)
        # ConfigParser treats "%" as interpolation; URL-encoded passwords contain it.
        config.set_main_option("sqlalchemy.url", rendered.replace("%", "%%"))
    return config


def run_migrations(engine_or_url: Engine | str | URL) -> None:
    """Upgrade the database to the newest schema (``alembic upgrade head``).

    Safe when several processes start at once: on PostgreSQL the upgrade runs inside one
    transaction holding an advisory lock, so the second process waits and then finds the schema
    at head; on SQLite the ``BEGIN IMMEDIATE`` write lock does the same. Raises
    :class:`StorageUnavailableError` if the database cannot be reached.
    """
    owned = not isinstance(engine_or_url, Engine)
    engine = engine_or_url if isinstance(engine_or_url, Engine) else make_engine(engine_or_url)
    try:
        connection = _connect(engine)
        with connection, connection.begin():
            if connection.dialect.name == "postgresql":
                # Transaction-scoped: released at COMMIT/ROLLBACK, even if this process dies.
                connection.execute(
                    text("SELECT pg_advisory_xact_lock(:key)"), {"key": MIGRATION_LOCK_KEY}
                )
            config = alembic_config()
            # env.py runs on this connection, inside this transaction (see migrations/env.py).
            config.attributes["connection"] = connection
            command.upgrade(config, "head")
    finally:
        if owned:
            engine.dispose()


def _connect(engine: Engine) -> Connection:
    try:
        return engine.connect()
    except SQLAlchemyError as exc:
        url = engine.url.render_as_string(hide_password=True)
        raise StorageUnavailableError(f"database {url} is unavailable: {exc}") from exc


def check_connection(engine: Engine) -> None:
    """Round-trip ``SELECT 1``; raise :class:`StorageUnavailableError` if that fails."""
    connection = _connect(engine)
    try:
        with connection:
            connection.execute(text("SELECT 1"))
    except SQLAlchemyError as exc:
        url = engine.url.render_as_string(hide_password=True)
        raise StorageUnavailableError(f"database {url} is unavailable: {exc}") from exc


#: The table Alembic keeps the schema revision in: present in every database den3d created.
ALEMBIC_VERSION_TABLE = "alembic_version"


def _sqlite_file(url: URL) -> Path | None:
    """The file a SQLite URL names (``None`` for in-memory databases)."""
    if _is_sqlite_memory(url):
        return None
    database = url.database or ""
    if database.startswith("file:"):  # URI filename: file:path?mode=...
        database = database[len("file:") :].split("?", 1)[0]
    return Path(database).expanduser()


def copy_sqlite_file(source: Path, target: Path) -> None:
    """A consistent copy of a SQLite database that may be in use (SQLite's online backup), for
    tools that keep a benchmark's database (``den3d bench scale --keep-database``)."""
    target.parent.mkdir(parents=True, exist_ok=True)
    with sqlite3.connect(source) as src, sqlite3.connect(target) as dst:
        src.backup(dst)


def open_existing_database(url: str | URL) -> Engine:
    """An engine for a den3d database that already exists; never creates one.

    For commands that only read or change an existing database. SQLite: the file must exist
    (connecting would create it) and hold the schema; in-memory databases never exist.
    PostgreSQL: it must answer and hold the schema. Raises :class:`DatabaseMissingError` or
    :class:`StorageUnavailableError`; both name the URL with its password masked. A string that
    is no URL at all is a ValueError (which never repeats the string: it may hold a password).
    """
    try:
        parsed = normalise_url(url)
    except ArgumentError as exc:
        raise ValueError(
            "the database URL is not a URL (sqlite:///PATH or postgresql+psycopg://...)"
        ) from exc
    shown = parsed.render_as_string(hide_password=True)
    if parsed.get_backend_name() == "sqlite":
        path = _sqlite_file(parsed)
        if path is None:
            raise DatabaseMissingError(f"{shown} is an in-memory database: nothing is stored")
        if not path.is_file():
            raise DatabaseMissingError(f"no database at {shown}: {path} does not exist")
    engine = make_engine(parsed)
    try:
        # DEFERRED: on SQLite, looking at the schema must not take the write lock.
        with _connect(engine.execution_options(**DEFERRED_BEGIN)) as connection:
            migrated = inspect(connection).has_table(ALEMBIC_VERSION_TABLE)
    except BaseException:
        engine.dispose()
        raise
    if not migrated:
        engine.dispose()
        raise DatabaseMissingError(
            f"{shown} holds no den3d schema (no {ALEMBIC_VERSION_TABLE} table): it was "
            "never migrated"
        )
    return engine
