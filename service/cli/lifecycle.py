"""``den3d categories``, ``examples``, ``changes`` and ``recognitions``: the HTTP client's
commands that list or edit what den3d knows."""

from __future__ import annotations

import argparse
from typing import Any

from service.cli.common import _add_client_arguments, _nonempty, _run_client_command, _usage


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


def register(sub: Any) -> None:
    """``categories``, ``examples``, ``changes`` and ``recognitions``: the routes that edit
    what den3d knows."""
    _register_categories(sub)
    _register_examples(sub)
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


def _register_categories(sub: Any) -> None:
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


def _register_examples(sub: Any) -> None:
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
