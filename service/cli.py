"""``den3d`` command line: serve, worker, models, jobs, reembed, evaluate, recognize, teach."""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import os
import signal
import sys
import threading
from typing import Any

from pydantic import ValidationError

from service.settings import Settings
from service.supervisor import WorkerSupervisor, restart_policy

log = logging.getLogger("den3d.cli")


def _settings(**overrides: Any) -> Settings:
    try:
        return Settings(**{k: v for k, v in overrides.items() if v is not None})
    except ValidationError as exc:
        raise SystemExit(f"den3d: invalid settings:\n{exc}") from exc


def _logging(level: str) -> None:
    from service import logs

    logs.install()
    logging.basicConfig(
        level=level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )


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
        raise SystemExit(
            f"den3d: {exc}\n(set DEN3D_DATABASE_URL to the service's database; only "
            "`den3d serve`, `den3d worker` and migrations create one)"
        ) from exc


def _catalog(settings: Settings) -> Any:
    """The database-only core (service/catalog.py) on the existing database: no torch."""
    from service.catalog import Catalog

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
    from service import http_server
    from service.app import create_app

    settings = _settings(host=args.host, port=args.port)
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
        worker.start()  # restarts it with backoff whenever it dies (service/supervisor.py)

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
    from service.worker import LearningWorker

    settings = _settings()
    _logging(settings.log_level)
    if settings.worker_nice and hasattr(os, "nice"):
        os.nice(settings.worker_nice)  # recognize first on shared cores (issue 7)
    torch.set_num_threads(1)  # leave the other cores to the API process
    sessions = _sessions(settings)
    # The worker learns on stored features and never embeds: it needs the backbone's identity,
    # not the network (building it costs seconds at start-up and ~50 MB RSS).
    identity, dim = backbone_identity(settings)
    worker = LearningWorker(settings, sessions, feature_identity=identity, feature_dim=dim)
    worker.install_signal_handlers()
    _stop_with_parent(worker.stop_event)
    if args.once:
        worker.run_once()
    else:
        worker.run_forever()
    return 0


def cmd_models(args: argparse.Namespace) -> int:
    """list / show / activate through the catalog the API's routes use (service/catalog.py)."""
    settings = _settings()
    if args.action != "list" and args.version is None:
        raise SystemExit(f"den3d models {args.action} needs a VERSION")
    catalog = _catalog(settings)
    if args.action == "list":
        _print_versions(catalog.models(limit=1000), args.json)
        return 0
    from service.errors import ServiceError

    if args.action == "show":
        try:
            detail = catalog.model(args.version)
        except ServiceError as exc:
            raise SystemExit(exc.detail) from exc
        _print(detail.model_dump(exclude={"active", "novelty"}), args.json)
        return 0
    # activate: the API's own check, against the identity of the configured backbone;
    # computing that identity builds no network (as the worker does).
    from service.bootstrap import backbone_identity

    identity, dim = backbone_identity(settings)
    try:
        catalog.activate(args.version, "cli", feature_identity=identity, feature_dim=dim)
    except ServiceError as exc:
        raise SystemExit(f"den3d: {exc.detail}") from exc
    print(f"active version is now {args.version}")
    return 0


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
            print(
                f"{mark} v{r['version']:<4} parent={r['parent_version']} "
                f"categories={len(r['categories'])} hidden={r['hidden_sizes']} "
                f"params={r['params']} val_acc={r['validation_accuracy']} "
                f"created={r['created_at']}"
            )


def cmd_jobs(args: argparse.Namespace) -> int:
    jobs = _catalog(_settings()).jobs(args.limit, args.status)
    if args.json:
        _print([j.model_dump() for j in jobs], True)
    else:
        for j in jobs:
            note = (j.message or j.error or "").strip().splitlines()
            print(
                f"{j.id}  {j.status:<9} {_job_result(j.result_version)} "
                f"attempts={j.attempts} created={j.created_at} {note[0] if note else ''}"
            )
    return 0


def _job_result(version: int | None) -> str:
    """The version a job produced, or a dash: queued, running, failed or nothing learned."""
    return f"result=v{version}" if version is not None else "result=-"


def cmd_reembed(args: argparse.Namespace) -> int:
    from service.reembed import reembed_all

    settings = _settings()
    _logging(settings.log_level)
    sessions = _existing_sessions(settings)
    n = reembed_all(settings, sessions, batch_size=args.batch_size)
    print(f"re-embedded {n} examples; a learning job rebuilds the head on the new features")
    return 0


# ---------------------------------------------------------------------- HTTP client commands
# recognize / teach talk to a running server through service.client (not to the database), so
# they work from any machine that can reach the API, with the key's role checked as usual.
EXIT_API_ERROR = 1
EXIT_UNREACHABLE = 3


def _add_client_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--url", default=None, help="server URL (DEN3D_URL, default http://127.0.0.1:8000)"
    )
    p.add_argument("--key", default=None, help="API key, sent as Bearer (DEN3D_API_KEY)")
    p.add_argument("--timeout", type=float, default=30.0, help="seconds per request")
    p.add_argument("--json", action="store_true", help="print the API's JSON answer")


def _run_client_command(args: argparse.Namespace, call: Any, show: Any) -> int:
    from service.client import Den3dAPIError, Den3dClient, Den3dConnectionError

    try:
        with Den3dClient(args.url, args.key, timeout_s=args.timeout) as client:
            result = call(client)
    except Den3dAPIError as exc:
        if args.json:
            print(exc.problem.model_dump_json(indent=2), file=sys.stderr)
        else:
            print(f"den3d: {exc.status} {exc.problem.title}: {exc.detail}", file=sys.stderr)
        return EXIT_API_ERROR
    except Den3dConnectionError as exc:
        print(
            f"den3d: cannot reach the server ({exc}); is `den3d serve` running? "
            "(--url / DEN3D_URL)",
            file=sys.stderr,
        )
        return EXIT_UNREACHABLE
    except (OSError, ValueError) as exc:  # unreadable files, wrong number of views
        print(f"den3d: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(result.model_dump_json(indent=2))
    else:
        show(result)
    return 0


def _usage(message: str) -> int:
    print(message, file=sys.stderr)
    return 2


def cmd_recognize(args: argparse.Namespace) -> int:
    if (args.cloud is None) == (not args.views):
        return _usage("den3d recognize: give three view images or --cloud FILE (not both)")
    if args.views and len(args.views) != 3:
        return _usage(f"den3d recognize: expected 3 view images, got {len(args.views)}")

    def show(r: Any) -> None:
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

    return _run_client_command(
        args,
        lambda c: c.recognize(args.views or None, cloud=args.cloud, top_k=args.top_k),
        show,
    )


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

    def show(r: Any) -> None:
        stored = f"stored {r.examples_stored} example{'s' * (r.examples_stored != 1)}"
        job = r.job
        if job is None:
            print(
                f"{stored} of {r.category!r}; learning job {r.job_id} queued "
                f"(den3d teach --wait blocks until it ends)"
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

    return _run_client_command(args, call, show)


#: ``den3d bench|loadtest|evaluate`` live in tooling/ (a client of this package, installed with
#: the bench / eval extras, not in the Docker image): command -> (module, extra, help line).
#: The module is imported only when its command runs and parses the rest itself
#: (``main(argv)``), so ``den3d --help`` and ``den3d serve`` import none of it.
TOOLS: dict[str, tuple[str, str, str]] = {
    "bench": (
        "tooling.bench",
        "bench",
        "benchmarks: service|recognize|learn|backbone (real server on loopback, or the backbone)",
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
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("den3d")
    except PackageNotFoundError:  # running from a source tree that was never installed
        return "unknown (not installed)"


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
    s.set_defaults(func=cmd_serve)

    w = sub.add_parser("worker", help="run a learning worker")
    w.add_argument("--once", action="store_true", help="run at most one job, then exit")
    w.set_defaults(func=cmd_worker)

    m = sub.add_parser("models", help="list, show or activate model versions")
    m.add_argument(
        "action",
        choices=["list", "show", "activate"],
        help="list versions, show VERSION, or activate VERSION (roll back/forward)",
    )
    m.add_argument("version", nargs="?", type=int, help="model version (show, activate)")
    m.add_argument("--json", action="store_true", help="print JSON instead of text")
    m.set_defaults(func=cmd_models)

    j = sub.add_parser("jobs", help="list learning jobs")
    j.add_argument("action", choices=["list"], help="list the most recent jobs, newest first")
    j.add_argument("--limit", type=int, default=20, help="most jobs to list (default 20)")
    j.add_argument(
        "--status",
        choices=["queued", "running", "succeeded", "failed"],
        help="only jobs in this status",
    )
    j.add_argument("--json", action="store_true", help="print JSON instead of text")
    j.set_defaults(func=cmd_jobs)

    r = sub.add_parser("reembed", help="re-embed stored originals with the configured backbone")
    r.add_argument(
        "--batch-size",
        type=int,
        default=64,
        help="examples embedded per backbone call (default 64)",
    )
    r.set_defaults(func=cmd_reembed)

    rc = sub.add_parser("recognize", help="recognize an object (3 view images or --cloud)")
    rc.add_argument("views", nargs="*", help="view_0 view_1 view_2 (PNG/JPEG)")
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

    _add_tools(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
