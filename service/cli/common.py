"""What every ``den3d`` command shares: settings, the deployment it touches (said on stderr
first), database sessions, the HTTP client's options and exit codes, printing."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import sys
from dataclasses import dataclass
from typing import Any

from service.settings import Settings, SettingsError, load_settings

log = logging.getLogger("den3d.cli")


#: The light client's default server URL (den3d_client.DEFAULT_URL), without importing httpx.
DEFAULT_SERVER_URL = "http://127.0.0.1:8000"


def _settings(**overrides: Any) -> Settings:
    try:
        return load_settings(**overrides)
    except SettingsError as exc:
        raise SystemExit(f"den3d: invalid settings:\n{exc}") from exc


@dataclass(frozen=True)
class Target:
    """The deployment a command touches: a server (``http``) or a database, and who said so."""

    http: bool
    url: str
    source: str  # "--url", "DEN3D_URL", "--database-url", "DEN3D_DATABASE_URL" or "default"

    def shown(self) -> str:
        """The URL as it may be printed: any password masked."""
        if self.http:
            return _masked_server_url(self.url)
        from storage.db import masked_url

        return masked_url(self.url)

    def announce(self) -> None:
        """One line on stderr (stdout stays the answer, ``--json`` included)."""
        what = "server" if self.http else "database"
        print(f"den3d: {what} {self.shown()} (from {self.source})", file=sys.stderr)


def _masked_server_url(url: str) -> str:
    from urllib.parse import urlsplit, urlunsplit

    parts = urlsplit(url)
    if parts.password is None:
        return url
    host = parts.hostname or ""
    netloc = f"{parts.username or ''}:***@{host}" + (f":{parts.port}" if parts.port else "")
    return urlunsplit(parts._replace(netloc=netloc))


def _server_target(url: str | None) -> Target:
    """Where the HTTP commands go: ``--url``, else ``DEN3D_URL``, else the local default."""
    if url:
        return Target(True, url.rstrip("/"), "--url")
    env = os.environ.get("DEN3D_URL")
    if env:
        return Target(True, env.rstrip("/"), "DEN3D_URL")
    return Target(True, DEFAULT_SERVER_URL, "default")


def _database_target(database_url: str | None) -> Target:
    """The database of serve, worker and reembed: ``--database-url``, else the settings'."""
    if database_url:
        return Target(False, database_url, "--database-url")
    env = "DEN3D_DATABASE_URL" in os.environ
    return Target(False, _settings().database_url, "DEN3D_DATABASE_URL" if env else "default")


def _ops_target(args: argparse.Namespace) -> Target:
    """``models`` and ``jobs``: a server (with a key; no database credentials needed) or a
    database. Options win; with neither, the one environment variable set; both set is refused
    rather than guessed (the two may be different deployments)."""
    if args.url and args.database_url:
        raise SystemExit("den3d: give --url (a server) or --database-url (a database), not both")
    if args.url or args.database_url:
        return _server_target(args.url) if args.url else _database_target(args.database_url)
    server, database = os.environ.get("DEN3D_URL"), os.environ.get("DEN3D_DATABASE_URL")
    if server and database:
        raise SystemExit(
            "den3d: both DEN3D_URL and DEN3D_DATABASE_URL are set and may name different "
            "deployments: pass --url or --database-url to say which one this command touches"
        )
    return _server_target(None) if server else _database_target(None)


def _logging(level: str) -> None:
    from service.observability import logs

    logs.install()
    logging.basicConfig(level=level.upper(), format=logs.FORMAT)


def _sessions(settings: Settings) -> Any:
    from service.bootstrap import open_database

    return open_database(settings).sessions


def _existing_sessions(settings: Settings) -> Any:
    """Sessions on the configured database, which must already exist.

    The commands that read or change a database (models, jobs, reembed) never create one: run
    in the wrong directory, they would otherwise make an empty ``./var/den3d.db`` and print
    nothing. Exits non-zero naming the URL (password masked); an existing database is brought
    to the current schema as ``serve`` would.
    """
    from service.bootstrap import open_existing
    from storage.errors import StorageError

    try:
        return open_existing(settings).sessions
    except (StorageError, ValueError) as exc:  # ValueError: not a SQLite/PostgreSQL URL
        raise SystemExit(f"den3d: {exc}\n{_creation_hint(settings.database_url)}") from exc


def _creation_hint(database_url: str) -> str:
    """What makes a database, which differs by engine: den3d creates a SQLite file, but on
    PostgreSQL only the schema, in a database ``createdb`` made."""
    where = "(set --database-url or DEN3D_DATABASE_URL to the service's database; "
    if database_url.startswith("sqlite"):
        return where + "`den3d serve`, `den3d worker` and migrations create a SQLite file)"
    return where + (
        "on PostgreSQL `createdb NAME` creates the database, then `den3d serve`, "
        "`den3d worker` and migrations create its tables)"
    )


def _catalog(settings: Settings) -> Any:
    """The database-only core (service/runtime/catalog.py) on the existing database: no torch."""
    from service.runtime.catalog import Catalog

    return Catalog(_existing_sessions(settings))


def _print(data: Any, as_json: bool) -> None:
    if as_json:
        print(json.dumps(data, indent=2, default=str))
        return
    if isinstance(data, list):
        for row in data:
            print("  ".join(f"{k}={v}" for k, v in row.items()))
    elif isinstance(data, dict):
        for k, v in data.items():
            print(f"{k}: {v}")


# ---------------------------------------------------------------------- HTTP client commands
# recognize / teach talk to a running server through service.cli.client (not to the database), so
# they work from any machine that can reach the API, with the key's role checked as usual.
EXIT_API_ERROR = 1


EXIT_UNREACHABLE = 3


def _add_client_arguments(p: argparse.ArgumentParser, *, json_help: str | None = None) -> None:
    p.add_argument(
        "--url", default=None, help="server URL (DEN3D_URL, default http://127.0.0.1:8000)"
    )
    p.add_argument("--key", default=None, help="API key, sent as Bearer (DEN3D_API_KEY)")
    p.add_argument("--timeout", type=float, default=30.0, help="seconds per request")
    p.add_argument("--json", action="store_true", help=json_help or "print the API's JSON answer")


def _add_ops_arguments(p: argparse.ArgumentParser) -> None:
    """``models`` / ``jobs``: a server with a key, or a database."""
    _add_client_arguments(p, json_help="print JSON instead of text")
    p.add_argument(
        "--database-url",
        default=None,
        help="work on this database instead of a server (DEN3D_DATABASE_URL); give this or --url",
    )


def _add_database_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--database-url",
        default=None,
        help="SQLAlchemy URL of the service's database (DEN3D_DATABASE_URL, "
        "default sqlite:///./var/den3d.db)",
    )


def _run_client_command(
    args: argparse.Namespace,
    call: Any,
    show: Any,
    target: Target | None = None,
    *,
    dump_json: bool | None = None,
) -> int:
    """``call(client)`` against the target server, then ``show(result)``; API errors,
    an unreachable server and bad files become exit statuses 1, 3 and 2. With ``--json`` the
    answer is printed as the API's JSON unless ``show`` prints it (``dump_json`` False; the
    default for ``models`` / ``jobs``, whose ``target`` is passed in)."""
    from service.cli.client import Den3dAPIError, Den3dClient, Den3dConnectionError

    if dump_json is None:
        dump_json = target is None
    target = target or _server_target(args.url)
    target.announce()
    try:
        with Den3dClient(target.url, args.key, timeout_s=args.timeout) as client:
            result = call(client)
    except Den3dAPIError as exc:
        if args.json:
            print(json.dumps(dataclasses.asdict(exc.problem), indent=2), file=sys.stderr)
        else:
            print(f"den3d: {exc.status} {exc.problem.title}: {exc.detail}", file=sys.stderr)
        return EXIT_API_ERROR
    except Den3dConnectionError as exc:
        print(
            f"den3d: cannot reach the server at {target.shown()} ({exc}); is `den3d serve` "
            "running? (--url / DEN3D_URL)",
            file=sys.stderr,
        )
        return EXIT_UNREACHABLE
    except (OSError, ValueError) as exc:  # unreadable files, wrong number of views
        print(f"den3d: {exc}", file=sys.stderr)
        return 2
    if dump_json and args.json and hasattr(result, "model_dump_json"):
        print(result.model_dump_json(indent=2))
    elif (
        dump_json
        and args.json
        and dataclasses.is_dataclass(result)
        and not isinstance(result, type)
    ):
        print(json.dumps(dataclasses.asdict(result), indent=2, default=str))  # the light client's
    else:
        show(result)
    return 0


def _usage(message: str) -> int:
    print(message, file=sys.stderr)
    return 2


def _nonempty(value: str, what: str) -> str | None:
    """A usage message when a name or id given on the command line is blank."""
    return None if value.strip() else f"{what} must not be empty"
