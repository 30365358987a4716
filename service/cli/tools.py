"""``den3d bench``, ``loadtest`` and ``evaluate``: commands that live in ``tooling/``, imported
only when one runs."""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import Any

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


def register(sub: Any) -> None:
    """One command per entry of :data:`TOOLS`."""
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
