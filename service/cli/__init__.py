"""``den3d`` command line: serve, worker, models, jobs, reembed, evaluate, and the HTTP client
commands recognize, teach, correct, categories, examples, changes, recognitions; backup and
restore (service/cli/backup.py).

Every command first says on stderr which deployment it touches: the server URL or the database
URL (password masked), and where that came from (an option, an environment variable or the
default), so ``models activate`` is never run against the wrong fleet unnoticed. ``models`` and
``jobs`` work either way: over HTTP with a key (``--url`` / ``DEN3D_URL``), or on the database
(``--database-url`` / ``DEN3D_DATABASE_URL``).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import logging
import os
import signal
import sys
import threading
from dataclasses import dataclass
from typing import Any

from service.cli.backup import add_commands as add_backup_commands
from service.learning.supervisor import WorkerSupervisor, restart_policy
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


# ---------------------------------------------------------------------- commands
class _Stopped(Exception):
    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


def cmd_serve(args: argparse.Namespace) -> int:
    from service.api import http_server
    from service.api.app import create_app

    settings = _settings(host=args.host, port=args.port, database_url=args.database_url)
    # Before uvicorn and the worker start: a database that cannot be opened is one line and
    # exit status 1, not a lifespan traceback and a worker restarted with backoff.
    _open_at_start(settings, "serve").dispose()
    _database_target(args.database_url).announce()
    _logging(settings.log_level)
    worker: WorkerSupervisor | None = None
    if settings.start_worker and not args.no_worker:
        env = dict(
            os.environ,
            DEN3D_DATABASE_URL=settings.database_url,
            DEN3D_WORKER_PARENT_PID=str(os.getpid()),
        )
        worker = WorkerSupervisor.for_command(
            [sys.executable, "-m", "service.cli", "worker"], env, restart_policy(settings)
        )
        worker.start()  # restarts it with backoff whenever it dies (service/learning/supervisor.py)

    # uvicorn shuts down gracefully on SIGTERM/SIGINT, then re-raises the signal under the
    # handler that was installed before it: this one, so the `finally` below still stops the
    # worker (the default handler would kill this process and orphan it) and we exit 0.
    def stopped(signum: int, _frame: Any) -> None:
        raise _Stopped(signum)

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, stopped)
    try:
        # uvicorn with header/body timeouts, header and connection limits, TLS, proxies.
        http_server.run(create_app(settings), settings)
    except _Stopped as stop:
        log.info("stopped by signal %s", stop.signum)
    finally:
        if worker is not None:
            worker.stop()  # SIGTERM (finishes its job), SIGKILL after 60 s
    return 0


def _open_at_start(settings: Settings, command: str) -> Any:
    """The database of ``serve`` / ``worker`` (created and migrated, as
    :func:`service.bootstrap.open_database`); exits with one line naming it when it cannot be
    opened: unreachable, or a PostgreSQL database that was never created (``createdb``)."""
    from service.bootstrap import open_database
    from storage.errors import StorageError

    try:
        return open_database(settings)
    except (StorageError, ValueError) as exc:  # ValueError: not a SQLite/PostgreSQL URL
        raise SystemExit(f"den3d {command}: {' '.join(str(exc).split())}") from exc


def _stop_with_parent(stop: threading.Event) -> None:
    """A worker started by ``den3d serve`` stops (after its job) when that process is gone.

    ``serve`` stops its worker on SIGTERM/SIGINT, but a ``kill -9`` of ``serve`` cannot, and an
    orphaned worker would keep learning against the database with nobody to stop it.
    """
    raw = os.environ.get("DEN3D_WORKER_PARENT_PID", "")
    if not raw.isdigit():
        return
    parent = int(raw)

    def watch() -> None:
        while not stop.wait(1.0):
            if os.getppid() != parent:
                log.warning("den3d serve (pid %s) is gone; stopping after the current job", parent)
                stop.set()

    threading.Thread(target=watch, name="den3d-parent-watch", daemon=True).start()


def cmd_worker(args: argparse.Namespace) -> int:
    import torch

    from service.bootstrap import backbone_identity
    from service.learning.wake import WakeListener
    from service.learning.worker import LearningWorker

    settings = _settings(database_url=args.database_url)
    _logging(settings.log_level)
    if settings.worker_nice and hasattr(os, "nice"):
        os.nice(settings.worker_nice)  # recognize gets the CPU first
    torch.set_num_threads(1)  # leave the other cores to the API process
    from service.observability import tracing

    database = _open_at_start(settings, "worker")
    _database_target(args.database_url).announce()
    traced = tracing.configure(settings, "worker")
    traced.instrument_engine(database.engine)
    # The worker learns on stored features and never embeds: it needs the backbone's identity,
    # not the network (building it costs seconds at start-up and ~50 MB RSS).
    identity, dim = backbone_identity(settings)
    worker = LearningWorker(
        settings, database.sessions, feature_identity=identity, feature_dim=dim, tracing=traced
    )
    worker.wake = WakeListener.from_env()  # set by den3d serve for the worker it supervises
    worker.install_signal_handlers()
    _stop_with_parent(worker.stop_event)
    try:
        if args.once:
            worker.run_once()
        else:
            worker.run_forever()
    finally:
        traced.shutdown()
    return 0


def cmd_models(args: argparse.Namespace) -> int:
    """list / show / activate / discard / pin / unpin: over HTTP (the API's routes, a key's
    role checked) or on the database through the catalog those routes use
    (service/runtime/catalog.py)."""
    if args.action != "list" and args.version is None:
        raise SystemExit(f"den3d models {args.action} needs a VERSION")
    target = _ops_target(args)
    if target.http:
        return _run_client_command(
            args, lambda c: _models_over_http(c, args), lambda r: _show_models(args, r), target
        )
    target.announce()
    settings = _settings(database_url=target.url)
    catalog = _catalog(settings)
    from service.errors import ServiceError

    try:
        if args.action == "list":
            result: Any = catalog.models(limit=1000)
        elif args.action == "show":
            result = catalog.model(args.version)
        elif args.action in ("pin", "unpin"):
            result = catalog.pin(args.version, args.action == "pin")
        elif args.action == "discard":
            result = catalog.discard(args.version, "cli")
        else:
            # activate: the API's own check, against the identity of the configured backbone;
            # computing that identity builds no network (as the worker does).
            from service.bootstrap import backbone_identity

            identity, dim = backbone_identity(settings)
            result = catalog.activate(
                args.version, "cli", feature_identity=identity, feature_dim=dim
            )
    except ServiceError as exc:
        raise SystemExit(f"den3d: {exc.detail}") from exc
    from service.api.schemas import ModelList, ModelVersionDetail

    shown = ModelList if args.action == "list" else ModelVersionDetail
    _show_models(args, shown.model_validate(result, from_attributes=True))
    return 0


def _models_over_http(client: Any, args: argparse.Namespace) -> Any:
    if args.action == "list":
        return client.models(limit=1000)
    call = {
        "show": client.model,
        "activate": client.activate,
        "discard": client.discard,
        "pin": client.pin,
        "unpin": client.unpin,
    }[args.action]
    return call(args.version)


def _show_models(args: argparse.Namespace, result: Any) -> None:
    """The same lines whether the answer came over HTTP or from the database."""
    if args.action == "list":
        _print_versions(result, args.json)
    elif args.action == "show" or args.json:
        _print(result.model_dump(mode="json", exclude={"active", "novelty"}), args.json)
    elif args.action in ("pin", "unpin"):
        said = "pinned: its weights are kept" if args.action == "pin" else "unpinned"
        print(f"v{args.version} is {said}")
    elif args.action == "discard":
        print(f"v{args.version} is discarded (it stays in the history; activate brings it back)")
    else:
        print(f"active version is now {args.version}")


def _print_versions(listed: Any, as_json: bool) -> None:
    rows = [
        {**v.model_dump(), "active": v.version == listed.active_version} for v in listed.versions
    ]
    if as_json:
        _print(rows, True)
    elif not rows:
        print("no model versions yet (a version is learned once two categories are taught)")
    else:
        for r in rows:
            mark = "*" if r["active"] else " "
            decision = f" decision={r['decision']}" if r.get("decision") else ""
            print(
                f"{mark} v{r['version']:<4} parent={r['parent_version']} "
                f"categories={len(r['categories'])} hidden={r['hidden_sizes']} "
                f"params={r['params']} val_acc={r['validation_accuracy']}{decision} "
                f"created={r['created_at']}"
            )


def cmd_jobs(args: argparse.Namespace) -> int:
    """list / show ID, over HTTP or on the database (as ``models``)."""
    if args.action == "show" and not (args.id or "").strip():
        raise SystemExit("den3d jobs show needs a job ID (den3d jobs list shows them)")
    target = _ops_target(args)

    def show(result: Any) -> None:
        if args.action == "show":
            _print(result.model_dump(mode="json"), args.json)
        elif args.json:
            _print([j.model_dump(mode="json") for j in result], True)
        else:
            for j in result:
                note = (j.message or j.error or "").strip().splitlines()
                print(
                    f"{j.id}  {j.status:<9} {_job_result(j.result_version)} "
                    f"attempts={j.attempts} created={j.created_at} {note[0] if note else ''}"
                )

    if target.http:

        def call(c: Any) -> Any:
            if args.action == "show":
                return c.job(args.id)
            return c.jobs(limit=args.limit, status=args.status)

        return _run_client_command(args, call, show, target)
    target.announce()
    catalog = _catalog(_settings(database_url=target.url))
    from service.api.schemas import Job

    if args.action == "show":
        from service.errors import ServiceError

        try:
            show(Job.model_validate(catalog.job(args.id), from_attributes=True))
        except ServiceError as exc:
            raise SystemExit(f"den3d: {exc.detail}") from exc
    else:
        show(
            [
                Job.model_validate(j, from_attributes=True)
                for j in catalog.jobs(args.limit, args.status)
            ]
        )
    return 0


def _job_result(version: int | None) -> str:
    """The version a job produced, or a dash: queued, running, failed or nothing learned."""
    return f"result=v{version}" if version is not None else "result=-"


def cmd_reembed(args: argparse.Namespace) -> int:
    from service.learning.reembed import reembed_all

    settings = _settings(database_url=args.database_url)
    _database_target(args.database_url).announce()
    _logging(settings.log_level)
    sessions = _existing_sessions(settings)
    n = reembed_all(settings, sessions, batch_size=args.batch_size)
    print(f"re-embedded {n} examples; a learning job rebuilds the head on the new features")
    return 0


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


def cmd_recognize(args: argparse.Namespace) -> int:
    if (args.cloud is None) == (not args.views):
        return _usage("den3d recognize: give three view images or --cloud FILE (not both)")
    show = _show_recognition
    if args.views and len(args.views) % 3:
        return _usage(f"den3d recognize: expected 3 view images per object, got {len(args.views)}")
    if len(args.views) > 3:  # several objects: one POST /v1/recognize/batch
        triplets = [args.views[i : i + 3] for i in range(0, len(args.views), 3)]

        def show_all(items: Any) -> None:
            for n, item in enumerate(items):
                print(f"object {n}:")
                if item.error is not None:
                    print(f"  not recognized: {item.error.detail}")
                else:
                    show(item.result)

        return _run_client_command(
            args, lambda c: c.recognize_batch(triplets, top_k=args.top_k), show_all
        )
    return _run_client_command(
        args,
        lambda c: c.recognize(args.views or None, cloud=args.cloud, top_k=args.top_k),
        show,
    )


def _show_recognition(r: Any) -> None:
    ranked = ", ".join(f"{s.label} {s.score:.2f}" for s in r.top_k)
    if r.known:
        print(f"{r.label}  (confidence {r.confidence:.2f}, model v{r.model_version})")
    else:
        print(
            f"unknown object: best guess {r.label!r} at confidence {r.confidence:.2f} "
            f"(model v{r.model_version}); teach it with `den3d teach LABEL ...`"
        )
    print(f"  top {len(r.top_k)}: {ranked}")
    if r.recognition_id:
        print(f"  recognition {r.recognition_id}")


def cmd_teach(args: argparse.Namespace) -> int:
    if (args.cloud is None) == (not args.views):
        return _usage("den3d teach: give view images (3 per example) or --cloud FILE")
    if args.views and len(args.views) % 3:
        return _usage(f"den3d teach: views come in threes, got {len(args.views)} images")

    def call(c: Any) -> Any:
        key = args.idempotency_key
        if args.cloud is not None:
            return c.teach(args.label, cloud=args.cloud, wait=args.wait, idempotency_key=key)
        examples = [args.views[i : i + 3] for i in range(0, len(args.views), 3)]
        return c.teach(args.label, examples=examples, wait=args.wait, idempotency_key=key)

    return _run_client_command(args, call, _show_taught)


def _show_taught(r: Any) -> None:
    """What a teach or a correct stored, what became of its learning job, how to undo it."""
    stored = f"stored {r.examples_stored} example{'s' * (r.examples_stored != 1)}"
    _say_taught(r, stored)
    if r.teach_id:
        print(f"  teach {r.teach_id} (undo: den3d examples forget-teach {r.teach_id})")


def _say_taught(r: Any, stored: str) -> None:
    job = r.job
    if job is None:
        print(
            f"{stored} of {r.category!r}; learning job {r.job_id} queued "
            f"(--wait blocks until it ends; den3d jobs show {r.job_id})"
        )
    elif job.status == "succeeded" and job.result_version is not None:
        print(
            f"{stored} of {r.category!r}; job {job.id} succeeded: "
            f"model v{job.result_version} is active"
        )
    elif job.status == "succeeded":
        print(f"{stored} of {r.category!r}; job {job.id} succeeded: {job.message or ''}")
    else:
        print(
            f"{stored} of {r.category!r}; job {job.id} {job.status}: "
            f"{job.error or job.message or 'still running'}"
        )


def cmd_correct(args: argparse.Namespace) -> int:
    """Tell the server a kept recognition really was LABEL (POST /v1/correct)."""
    for value, what in ((args.recognition_id, "RECOGNITION_ID"), (args.label, "LABEL")):
        problem = _nonempty(value, what)
        if problem is not None:
            return _usage(f"den3d correct: {problem}")

    def call(c: Any) -> Any:
        return c.correct(
            args.recognition_id, args.label, wait=args.wait, idempotency_key=args.idempotency_key
        )

    return _run_client_command(args, call, _show_taught)


# ---------------------------------------------------------- changes of what den3d knows
def _change_text(change: Any) -> str:
    """One line saying what a change does."""
    if change.kind == "forget_category":
        return f"forget category {change.category!r}"
    if change.kind == "rename":
        return f"rename {change.category!r} to {change.target!r}"
    if change.kind == "merge":
        return f"merge {change.category!r} into {change.target!r}"
    n = len(change.example_ids) or change.examples_affected
    return f"forget {n} example{'s' * (n != 1)} of {change.category!r}"


def _show_accepted(accepted: Any) -> None:
    change = accepted.change
    what = _change_text(change)
    kept = "deleted outright (purge)" if change.purge else "tombstoned"
    affected = f"{change.examples_affected} example{'s' * (change.examples_affected != 1)}"
    if change.kind in ("forget_category", "forget_examples"):
        affected += f" {kept}"
    if accepted.replayed:
        print(f"already done: change {change.id} ({what}, {affected}); nothing new")
    else:
        print(f"change {change.id}: {what} ({affected})")
    job = accepted.job
    if job is None:
        if change.applied_version is not None:
            print(f"  applied by model v{change.applied_version}")
        elif change.job_id:
            print(f"  learning job {change.job_id} queued (--wait blocks until it ends)")
    elif job.status == "succeeded" and job.result_version is not None:
        print(f"  job {job.id} succeeded: model v{job.result_version}")
    else:
        print(f"  job {job.id} {job.status}: {job.error or job.message or ''}".rstrip())


def _nonempty(value: str, what: str) -> str | None:
    """A usage message when a name or id given on the command line is blank."""
    return None if value.strip() else f"{what} must not be empty"


def cmd_categories(args: argparse.Namespace) -> int:
    action = args.action
    if action == "list":

        def show_list(listed: Any) -> None:
            if not listed.categories:
                print("no categories yet (den3d teach LABEL VIEWS... teaches one)")
            for c in listed.categories:
                out = "-" if c.output_index is None else c.output_index
                print(
                    f"{c.name}  examples={c.example_count} output={out} "
                    f"state={c.state or '-'} first_taught={c.first_taught_at}"
                )
                if c.note:
                    print(f"  {c.note}")

        from service.api.schemas import CategoryList

        return _run_client_command(
            args, lambda c: CategoryList(categories=c.categories()), show_list
        )
    problem = _nonempty(args.name, "NAME")
    if problem is None and action == "rename":
        problem = _nonempty(args.new_name, "NEW")
    if problem is None and action == "merge":
        problem = _nonempty(args.into, "INTO")
        if problem is None and args.into == args.name:
            problem = f"cannot merge {args.name!r} into itself"
    if problem is not None:
        return _usage(f"den3d categories {action}: {problem}")
    if action == "examples":
        return _list_examples(args)
    if action == "learn":

        def show_learn(r: Any) -> None:
            queued = f"{r.examples_queued} example{'s' * (r.examples_queued != 1)}"
            print(f"{r.category!r}: {queued} queued to be learned into the next version")
            job = r.job
            if job is None:
                print(f"  learning job {r.job_id} queued (--wait blocks until it ends)")
            elif job.status == "succeeded" and job.result_version is not None:
                print(f"  job {job.id} succeeded: model v{job.result_version}")
            else:
                print(f"  job {job.id} {job.status}: {job.error or job.message or ''}".rstrip())

        return _run_client_command(
            args, lambda c: c.learn_category(args.name, wait=args.wait), show_learn
        )

    def change(c: Any) -> Any:
        if action == "forget":
            return c.forget_category(args.name, purge=args.purge, wait=args.wait)
        if action == "rename":
            return c.rename_category(args.name, args.new_name, wait=args.wait)
        return c.merge_category(args.name, args.into, wait=args.wait)

    return _run_client_command(args, change, _show_accepted)


def _list_examples(args: argparse.Namespace) -> int:
    if args.limit < 1 or args.offset < 0:
        return _usage("den3d categories examples: --limit must be >= 1 and --offset >= 0")

    def show(listed: Any) -> None:
        shown = len(listed.examples)
        first = args.offset + 1 if shown else 0
        print(
            f"{listed.category!r}: {listed.total} stored example"
            f"{'s' * (listed.total != 1)} (showing {first}-{args.offset + shown})"
        )
        for e in listed.examples:
            learned = "-" if e.learned_version is None else f"v{e.learned_version}"
            split = "held-out" if e.held_out else "train"
            origin = f" from recognition {e.recognition_id}" if e.recognition_id else ""
            teach = f" teach={e.teach_id}" if e.teach_id else ""
            print(
                f"  {e.id}  {e.source:<7} {split:<8} learned={learned} "
                f"created={e.created_at}{teach}{origin}"
            )

    return _run_client_command(
        args, lambda c: c.category_examples(args.name, limit=args.limit, offset=args.offset), show
    )


def cmd_examples(args: argparse.Namespace) -> int:
    what = {"forget-correction": "RECOGNITION_ID", "forget-teach": "TEACH_ID"}.get(
        args.action, "ID"
    )
    problem = _nonempty(args.id, what)
    if problem is not None:
        return _usage(f"den3d examples {args.action}: {problem}")
    if args.action == "views":
        from pathlib import Path

        def save(c: Any) -> bytes:
            png: bytes = c.example_views(args.id)
            Path(args.output).write_bytes(png)  # an OSError here is reported like a bad path
            return png

        def show(png: bytes) -> None:
            print(f"wrote the three views of example {args.id} to {args.output} ({len(png)} bytes)")

        return _run_client_command(args, save, show)

    def change(c: Any) -> Any:
        if args.action == "forget":
            return c.forget_example(args.id, purge=args.purge, wait=args.wait)
        if args.action == "forget-teach":
            return c.forget_teach(args.id, purge=args.purge, wait=args.wait)
        return c.forget_correction(args.id, purge=args.purge, wait=args.wait)

    return _run_client_command(args, change, _show_accepted)


def cmd_changes(args: argparse.Namespace) -> int:
    if args.limit < 1:
        return _usage("den3d changes: --limit must be at least 1")
    from service.api.schemas import ChangeList

    def show(listed: Any) -> None:
        if not listed.changes:
            print("no changes yet (den3d categories forget|rename|merge makes one)")
        for ch in listed.changes:
            applied = "pending" if ch.applied_version is None else f"v{ch.applied_version}"
            purge = " purge" if ch.purge else ""
            print(
                f"#{ch.id}  {ch.created_at}  {_change_text(ch)}  "
                f"examples={ch.examples_affected}{purge} by={ch.requested_by} applied={applied}"
            )

    return _run_client_command(
        args, lambda c: ChangeList(changes=c.changes(limit=args.limit)), show
    )


def cmd_recognitions(args: argparse.Namespace) -> int:
    if args.limit < 1:
        return _usage("den3d recognitions: --limit must be at least 1")
    from service.api.schemas import RecognitionList

    def show(listed: Any) -> None:
        if not listed.recognitions:
            print("no recognitions kept yet")
        for r in listed.recognitions:
            known = {True: "known", False: "unknown", None: "-"}[r.known]
            version = "-" if r.model_version is None else f"v{r.model_version}"
            print(
                f"{r.id}  {r.label!r} confidence={r.confidence:.2f} {known} "
                f"model={version} created={r.created_at}"
            )

    return _run_client_command(
        args, lambda c: RecognitionList(recognitions=c.recognitions(limit=args.limit)), show
    )


def _add_change_parsers(sub: Any) -> None:
    """categories / examples / changes / recognitions: the routes that edit what den3d knows."""
    cat = sub.add_parser(
        "categories",
        help="list categories; forget, rename or merge one (admin); list its stored examples",
    )
    cs = cat.add_subparsers(dest="action", required=True)
    c = cs.add_parser("list", help="the categories, with example counts")
    _add_client_arguments(c)
    c = cs.add_parser("forget", help="forget a category: a new version learned without it")
    c.add_argument("name", help="the category to forget")
    c.add_argument(
        "--purge", action="store_true", help="delete its examples outright (not tombstoned)"
    )
    c.add_argument("--wait", action="store_true", help="block until the learning job ends")
    _add_client_arguments(c)
    c = cs.add_parser("rename", help="rename a category (a new version)")
    c.add_argument("name", help="the category's current name")
    c.add_argument("new_name", metavar="NEW", help="its new name (must not exist: merge then)")
    c.add_argument("--wait", action="store_true", help="block until the learning job ends")
    _add_client_arguments(c)
    c = cs.add_parser("merge", help="merge a category into another (a new version)")
    c.add_argument("name", help="the category that goes away")
    c.add_argument("into", help="the category that takes its examples")
    c.add_argument("--wait", action="store_true", help="block until the learning job ends")
    _add_client_arguments(c)
    c = cs.add_parser(
        "learn",
        help="learn a category the active version lacks (state not_learned, after a rollback)",
    )
    c.add_argument("name", help="the category")
    c.add_argument("--wait", action="store_true", help="block until the learning job ends")
    _add_client_arguments(c)
    c = cs.add_parser("examples", help="a category's stored examples")
    c.add_argument("name", help="the category")
    c.add_argument("--limit", type=int, default=50, help="most examples to list (default 50)")
    c.add_argument("--offset", type=int, default=0, help="examples to skip (default 0)")
    _add_client_arguments(c)
    cat.set_defaults(func=cmd_categories)

    ex = sub.add_parser(
        "examples", help="forget a stored example, one teach's examples or a wrong correction"
    )
    es = ex.add_subparsers(dest="action", required=True)
    e = es.add_parser("forget", help="forget one stored example: a new version without it")
    e.add_argument("id", metavar="ID", help="the example id (den3d categories examples NAME)")
    e.add_argument("--purge", action="store_true", help="delete it outright (not tombstoned)")
    e.add_argument("--wait", action="store_true", help="block until the learning job ends")
    _add_client_arguments(e)
    e = es.add_parser(
        "forget-teach",
        help="forget every example one teach stored: one change, one new version",
    )
    e.add_argument(
        "id", metavar="TEACH_ID", help="from the teach's answer (or den3d categories examples)"
    )
    e.add_argument("--purge", action="store_true", help="delete them outright (not tombstoned)")
    e.add_argument("--wait", action="store_true", help="block until the learning job ends")
    _add_client_arguments(e)
    e = es.add_parser(
        "forget-correction", help="forget the examples a correct of this recognition stored"
    )
    e.add_argument("id", metavar="RECOGNITION_ID", help="the recognition that was corrected")
    e.add_argument("--purge", action="store_true", help="delete them outright (not tombstoned)")
    e.add_argument("--wait", action="store_true", help="block until the learning job ends")
    _add_client_arguments(e)
    e = es.add_parser("views", help="save the PNG montage of an example's three views")
    e.add_argument("id", metavar="ID", help="the example id")
    e.add_argument("--output", "-o", required=True, help="PNG file to write")
    _add_client_arguments(e)
    ex.set_defaults(func=cmd_examples)

    ch = sub.add_parser(
        "changes", help="the changes asked for (forget, rename, merge), newest first"
    )
    ch.add_argument("--limit", type=int, default=50, help="most changes to list (default 50)")
    _add_client_arguments(ch)
    ch.set_defaults(func=cmd_changes)

    rg = sub.add_parser("recognitions", help="the kept recognitions, newest first")
    rg.add_argument("--limit", type=int, default=50, help="most to list (default 50)")
    _add_client_arguments(rg)
    rg.set_defaults(func=cmd_recognitions)


#: ``den3d bench|loadtest|evaluate`` live in tooling/ (a client of this package, installed with
#: the bench / eval extras, not in the Docker image): command -> (module, extra, help line).
#: The module is imported only when its command runs and parses the rest itself
#: (``main(argv)``), so ``den3d --help`` and ``den3d serve`` import none of it.
TOOLS: dict[str, tuple[str, str, str]] = {
    "bench": (
        "tooling.bench",
        "bench",
        "benchmarks: service|recognize|learn|scale|backbone|batch|overload "
        "(real server on loopback, or the backbone)",
    ),
    "loadtest": (
        "tooling.loadtest",
        "bench",
        "loopback load: 4 robots x 30 Hz recognize during learning",
    ),
    "evaluate": ("tooling.evaluate", "eval", "open-ended evaluation on a dataset"),
}


def _add_tools(sub: Any) -> None:
    for name, (_module, _extra, text) in TOOLS.items():
        # No options of its own (a NUL prefix never starts an argument): everything after the
        # command, --help included, goes to the tool's own parser.
        t = sub.add_parser(name, help=text, add_help=False, prefix_chars="\0")
        t.add_argument(
            "tool_argv",
            nargs=argparse.REMAINDER,
            help=f"the arguments of den3d {name} (den3d {name} --help lists them)",
        )
        t.set_defaults(func=_run_tool)


def _run_tool(args: argparse.Namespace) -> int:
    module, extra, _text = TOOLS[args.command]
    try:
        tool = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name not in ("tooling", module):
            raise
        print(
            f"den3d {args.command}: the tooling package is not installed (the runtime image "
            f"ships without it); from a den3d checkout: pip install -e '.[{extra}]'",
            file=sys.stderr,
        )
        return 2
    return int(tool.main(list(args.tool_argv)) or 0)


def _version() -> str:
    from service import __version__

    return __version__


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="den3d", description="Open-ended 3D object recognition service (3D_DEN)."
    )
    p.add_argument(
        "--version",
        action="version",
        version=f"%(prog)s {_version()}",
        help="print the installed den3d version and exit",
    )
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("serve", help="run the HTTP API (and one learning worker)")
    s.add_argument("--host", default=None, help="bind address (DEN3D_HOST, default 127.0.0.1)")
    s.add_argument("--port", type=int, default=None, help="port (DEN3D_PORT, default 8000)")
    s.add_argument("--no-worker", action="store_true", help="do not start a learning worker")
    _add_database_argument(s)
    s.set_defaults(func=cmd_serve)

    w = sub.add_parser("worker", help="run a learning worker")
    w.add_argument("--once", action="store_true", help="run at most one job, then exit")
    _add_database_argument(w)
    w.set_defaults(func=cmd_worker)

    m = sub.add_parser("models", help="list, show, activate, discard or pin model versions")
    m.add_argument(
        "action",
        choices=["list", "show", "activate", "discard", "pin", "unpin"],
        help="list versions, show VERSION, activate VERSION (roll back/forward, or promote a "
        "candidate), discard VERSION (turn a candidate or held version down), pin / unpin "
        "VERSION (keep its weights whatever DEN3D_VERSION_KEEP_WEIGHTS says, or not)",
    )
    m.add_argument("version", nargs="?", type=int, help="model version (all but list)")
    _add_ops_arguments(m)
    m.set_defaults(func=cmd_models)

    j = sub.add_parser("jobs", help="list learning jobs, or show one")
    j.add_argument(
        "action",
        choices=["list", "show"],
        help="list the most recent jobs, newest first; show ID: one job with its report",
    )
    j.add_argument("id", nargs="?", metavar="ID", help="the job id (show)")
    j.add_argument("--limit", type=int, default=20, help="most jobs to list (default 20)")
    j.add_argument(
        "--status",
        choices=["queued", "running", "succeeded", "failed"],
        help="only jobs in this status",
    )
    _add_ops_arguments(j)
    j.set_defaults(func=cmd_jobs)

    r = sub.add_parser("reembed", help="re-embed stored originals with the configured backbone")
    r.add_argument(
        "--batch-size",
        type=int,
        default=64,
        help="examples embedded per backbone call (default 64)",
    )
    _add_database_argument(r)
    r.set_defaults(func=cmd_reembed)

    rc = sub.add_parser(
        "recognize", help="recognize objects (3 view images each: more than 3 = one batch call)"
    )
    rc.add_argument("views", nargs="*", help="view_0 view_1 view_2 (PNG/JPEG), per object")
    rc.add_argument("--cloud", help="a point cloud: .npy (N x 3) or raw little-endian float32")
    rc.add_argument("--top-k", type=int, default=3, help="ranked labels to return (default 3)")
    _add_client_arguments(rc)
    rc.set_defaults(func=cmd_recognize)

    t = sub.add_parser("teach", help="teach a label (view images, 3 per example, or --cloud)")
    t.add_argument("label", help="category name to teach")
    t.add_argument("views", nargs="*", help="view images, three per example")
    t.add_argument("--cloud", help="a point cloud: .npy (N x 3) or raw little-endian float32")
    t.add_argument("--wait", action="store_true", help="block until the learning job ends")
    t.add_argument("--idempotency-key", help="reuse to make a retried command a no-op")
    _add_client_arguments(t)
    t.set_defaults(func=cmd_teach)

    co = sub.add_parser(
        "correct", help="say what a kept recognition really was (stores it as an example)"
    )
    co.add_argument("recognition_id", metavar="RECOGNITION_ID", help="from recognize's answer")
    co.add_argument("label", metavar="LABEL", help="the right category name")
    co.add_argument("--wait", action="store_true", help="block until the learning job ends")
    co.add_argument("--idempotency-key", help="reuse to make a retried command a no-op")
    _add_client_arguments(co)
    co.set_defaults(func=cmd_correct)

    _add_change_parsers(sub)
    add_backup_commands(sub)
    _add_tools(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
