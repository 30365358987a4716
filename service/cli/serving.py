"""``den3d serve`` (the HTTP API and, unless told not to, its own supervised learning worker)
and ``den3d worker``."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
from typing import Any

from service.cli.common import _add_database_argument, _database_target, _logging, _settings
from service.learning.supervisor import WorkerSupervisor, restart_policy
from service.settings import Settings

log = logging.getLogger("den3d.cli")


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


def register(sub: Any) -> None:
    """``serve`` and ``worker``."""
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
