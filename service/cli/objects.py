"""``den3d recognize``, ``den3d teach`` and ``den3d correct``: the HTTP client's object
commands."""

from __future__ import annotations

import argparse
from typing import Any

from service.cli.common import _add_client_arguments, _nonempty, _run_client_command, _usage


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


def register(sub: Any) -> None:
    """``recognize``, ``teach`` and ``correct``."""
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
