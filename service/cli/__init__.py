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

from service.cli import admin, backup, lifecycle, objects, serving, tools
from service.cli.admin import cmd_jobs, cmd_models, cmd_reembed
from service.cli.lifecycle import cmd_categories, cmd_changes, cmd_examples, cmd_recognitions
from service.cli.objects import cmd_correct, cmd_recognize, cmd_teach
from service.cli.serving import cmd_serve, cmd_worker
from service.cli.tools import TOOLS

__all__ = [
    "TOOLS",
    "build_parser",
    "cmd_categories",
    "cmd_changes",
    "cmd_correct",
    "cmd_examples",
    "cmd_jobs",
    "cmd_models",
    "cmd_recognitions",
    "cmd_recognize",
    "cmd_reembed",
    "cmd_serve",
    "cmd_teach",
    "cmd_worker",
    "main",
]

#: The command groups, in the order ``den3d --help`` lists their commands; each registers its
#: subparsers (``register(sub)``) and its commands' functions.
GROUPS = (serving, admin, objects, lifecycle, backup, tools)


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
    for group in GROUPS:
        group.register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)
