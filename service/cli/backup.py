"""``den3d backup PATH`` and ``den3d restore PATH``: a consistent copy of a live database.

* SQLite: SQLite's online backup API (what ``sqlite3 DB .backup PATH`` runs). The copy is one
  read transaction, so with the WAL journal it is a snapshot of the last commit before it began
  while teaching, learning and recognition go on writing; the result is a single database file
  with no ``-wal`` beside it.
* PostgreSQL: ``pg_dump --format=custom`` (one repeatable-read snapshot, taken while the
  service runs) and ``pg_restore`` into an existing, empty database. The password never goes on
  a command line: it is handed to the client programs in ``PGPASSWORD``.

A restore refuses a target that already holds den3d's schema unless ``--force`` is given (then
SQLite's file is overwritten page by page and PostgreSQL's objects are dropped first). The
restored database is checked to hold den3d's schema; ``serve`` brings an older schema up to date
on start, as it does for any database.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

#: The first bytes of the two kinds of backup file.
SQLITE_MAGIC = b"SQLite format 3\x00"
PG_DUMP_MAGIC = b"PGDMP"


class BackupError(Exception):
    """A backup or restore that could not be done; the message says why (no password in it)."""


@dataclass(frozen=True)
class BackupResult:
    engine: str  # "sqlite" or "postgresql"
    path: str
    bytes: int
    seconds: float


def _parse(database_url: str) -> Any:
    from sqlalchemy.exc import ArgumentError

    from storage.db import normalise_url

    try:
        return normalise_url(database_url)
    except ArgumentError as exc:
        raise BackupError(
            "the database URL is not a URL (sqlite:///PATH or postgresql+psycopg://...)"
        ) from exc


def _engine_name(url: Any) -> str:
    backend = str(url.get_backend_name())
    if backend not in ("sqlite", "postgresql"):
        raise BackupError(f"unsupported database {url.render_as_string(hide_password=True)}")
    return backend


def _sqlite_path(url: Any) -> Path:
    from storage.db import _sqlite_file

    path = _sqlite_file(url)
    if path is None:
        raise BackupError("an in-memory SQLite database holds nothing to back up or restore")
    return path


def _libpq(url: Any) -> tuple[str, dict[str, str]]:
    """A libpq connection URL without the password, and the environment that carries it."""
    env = dict(os.environ)
    if url.password is not None:
        env["PGPASSWORD"] = str(url.password)
    conninfo = url.set(drivername="postgresql", password=None)
    return conninfo.render_as_string(hide_password=False), env


def _program(name: str) -> str:
    found = shutil.which(name)
    if found is None:
        raise BackupError(
            f"{name} is not installed: PostgreSQL backups need the PostgreSQL client programs "
            "(Debian: apt-get install postgresql-client)"
        )
    return found


def _run(argv: list[str], env: dict[str, str], what: str) -> None:
    done = subprocess.run(argv, env=env, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        detail = (done.stderr or done.stdout).strip()
        password = env.get("PGPASSWORD")
        if password:
            detail = detail.replace(password, "***")
        raise BackupError(f"{what} failed (exit {done.returncode}): {detail}")


def _check_den3d(url: Any) -> None:
    """Raise unless ``url`` is a database holding den3d's schema."""
    from storage.db import open_existing_database
    from storage.errors import StorageError

    try:
        open_existing_database(url).dispose()
    except (StorageError, ValueError) as exc:
        raise BackupError(str(exc)) from exc


def _holds_tables(url: Any) -> bool:
    from sqlalchemy import inspect

    from storage.db import make_engine

    engine = make_engine(url)
    try:
        with engine.connect() as connection:
            return bool(inspect(connection).get_table_names())
    finally:
        engine.dispose()


def _kind_of_file(path: Path) -> str:
    with path.open("rb") as f:
        head = f.read(len(SQLITE_MAGIC))
    if head.startswith(SQLITE_MAGIC):
        return "sqlite"
    if head.startswith(PG_DUMP_MAGIC):
        return "postgresql"
    raise BackupError(f"{path} is neither a SQLite database nor a pg_dump custom-format archive")


def backup(database_url: str, path: Path) -> BackupResult:
    """Write a consistent backup of the den3d database at ``database_url`` to ``path``.

    The file is written beside ``path`` first and renamed into place, so an interrupted backup
    never leaves a truncated file under the name of a good one.
    """
    from storage.db import copy_sqlite_file

    url = _parse(database_url)
    engine = _engine_name(url)
    _check_den3d(url)
    path = path.expanduser()
    if path.is_dir():
        raise BackupError(f"{path} is a directory: give the backup file's path")
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f".{path.name}.partial")
    partial.unlink(missing_ok=True)
    t0 = time.perf_counter()
    try:
        if engine == "sqlite":
            copy_sqlite_file(_sqlite_path(url), partial)
        else:
            conninfo, env = _libpq(url)
            _run(
                [
                    _program("pg_dump"),
                    "--format=custom",
                    "--no-owner",
                    "--no-privileges",
                    f"--file={partial}",
                    f"--dbname={conninfo}",
                ],
                env,
                "pg_dump",
            )
        os.replace(partial, path)
    finally:
        partial.unlink(missing_ok=True)
    seconds = time.perf_counter() - t0
    return BackupResult(engine, str(path), path.stat().st_size, round(seconds, 3))


def restore(path: Path, database_url: str, *, force: bool = False) -> BackupResult:
    """Restore the backup at ``path`` into the database at ``database_url``.

    SQLite: the file is created (or, with ``force``, overwritten). PostgreSQL: the database must
    exist (``createdb``) and be empty unless ``force``. The service should be stopped while
    its database is restored.
    """
    from storage.db import copy_sqlite_file

    path = path.expanduser()
    if not path.is_file():
        raise BackupError(f"no backup at {path}")
    url = _parse(database_url)
    engine = _engine_name(url)
    kind = _kind_of_file(path)
    if kind != engine:
        raise BackupError(f"{path} is a {kind} backup; it cannot be restored into {engine}")
    shown = url.render_as_string(hide_password=True)
    t0 = time.perf_counter()
    if engine == "sqlite":
        target = _sqlite_path(url)
        if target.exists() and not force and _holds_tables(url):
            raise BackupError(f"{shown} already holds tables: pass --force to overwrite it")
        copy_sqlite_file(path, target)
    else:
        conninfo, env = _libpq(url)
        from storage.errors import StorageError

        try:
            occupied = _holds_tables(url)
        except StorageError as exc:
            raise BackupError(f"{exc} (create it first: createdb)") from exc
        if occupied and not force:
            raise BackupError(f"{shown} already holds tables: pass --force to replace them")
        argv = [_program("pg_restore"), "--no-owner", "--no-privileges", "--exit-on-error"]
        argv += ["--clean", "--if-exists"] if occupied else ["--single-transaction"]
        _run([*argv, f"--dbname={conninfo}", str(path)], env, "pg_restore")
    _check_den3d(url)
    seconds = time.perf_counter() - t0
    return BackupResult(engine, str(path), path.stat().st_size, round(seconds, 3))


def cmd_backup(args: argparse.Namespace) -> int:
    from service.cli.common import _database_target

    target = _database_target(args.database_url)
    target.announce()
    try:
        result = backup(target.url, Path(args.path))
    except BackupError as exc:
        print(f"den3d backup: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(asdict(result)))
    return 0


def cmd_restore(args: argparse.Namespace) -> int:
    from service.cli.common import _database_target

    target = _database_target(args.database_url)
    target.announce()
    try:
        result = restore(Path(args.path), target.url, force=args.force)
    except BackupError as exc:
        print(f"den3d restore: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(asdict(result)))
    return 0


def register(sub: Any) -> None:
    """Register ``backup`` and ``restore`` on the ``den3d`` command's subparsers."""
    b = sub.add_parser(
        "backup",
        help="write a consistent backup of the database (SQLite online backup, pg_dump)",
    )
    b.add_argument("path", help="the backup file to write (replaced atomically)")
    b.add_argument("--database-url", help="default: DEN3D_DATABASE_URL / the settings")
    b.set_defaults(func=cmd_backup)

    r = sub.add_parser(
        "restore", help="restore a backup into a database (a new SQLite file, an empty PG db)"
    )
    r.add_argument("path", help="a file written by den3d backup")
    r.add_argument("--database-url", help="default: DEN3D_DATABASE_URL / the settings")
    r.add_argument(
        "--force", action="store_true", help="overwrite a target that already holds tables"
    )
    r.set_defaults(func=cmd_restore)
