"""``den3d models``, ``den3d jobs`` (over HTTP with a key, or on the database) and
``den3d reembed`` (on the database)."""

from __future__ import annotations

import argparse
from typing import Any

from service.cli.common import (
    _add_database_argument,
    _add_ops_arguments,
    _catalog,
    _database_target,
    _existing_sessions,
    _logging,
    _ops_target,
    _print,
    _run_client_command,
    _settings,
)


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


def register(sub: Any) -> None:
    """``models``, ``jobs`` and ``reembed``."""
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
