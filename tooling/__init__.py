"""Tooling that drives den3d from outside: the benchmarks, the load test, the evaluation command.

Not part of the runtime: the Docker image ships ``service/``, ``models/`` and ``storage/`` only,
and what the tooling alone needs comes with the extras (``pip install 'den3d[bench]'``,
``'den3d[eval]'``). It is a client of :mod:`service`; nothing in :mod:`service` imports it:
``den3d bench|loadtest|evaluate`` (service/cli/tools.py) import it only when they run.
"""

from __future__ import annotations

import importlib.util
import sys

#: The modules each extra of pyproject.toml brings that the tooling imports (lazily).
EXTRAS: dict[str, tuple[str, ...]] = {"bench": ("psutil",), "eval": ("tqdm", "matplotlib")}


def missing_modules(extra: str) -> list[str]:
    """The modules of ``extra`` (a key of :data:`EXTRAS`) that cannot be imported here."""
    return [m for m in EXTRAS[extra] if importlib.util.find_spec(m) is None]


def require_extra(command: str, extra: str) -> None:
    """Exit 2 naming the extra to install when a module of ``extra`` is missing."""
    missing = missing_modules(extra)
    if missing:
        print(
            f"{command}: needs the {extra} extra (missing: {', '.join(missing)}); install it "
            f"with pip install 'den3d[{extra}]' (from a checkout: pip install -e '.[{extra}]')",
            file=sys.stderr,
        )
        raise SystemExit(2)
