"""Let an example run with whatever ``python`` started it.

The examples import den3d (``models``, ``service``) and its dependencies (numpy...). Started
from a checkout by a python that has them, they only need the repository root on ``sys.path``;
started by one that lacks them (the system python), they re-run themselves under the
project's ``.venv/bin/python`` (made by ``make venv``, ``make serve`` or ``make test``).
"""

from __future__ import annotations

import importlib
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
VENV = ROOT / ".venv"


def use_project_environment(*modules: str) -> None:
    """Make ``modules`` importable: repository root on ``sys.path``, else re-exec in the venv.

    Exits with a message naming what is missing when neither works.
    """
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    try:
        for name in modules:
            importlib.import_module(name)
    except ModuleNotFoundError as exc:
        python = VENV / "bin" / "python"
        if python.exists() and Path(sys.prefix).resolve() != VENV.resolve():
            os.execv(python, [str(python), *sys.argv])  # does not return
        raise SystemExit(
            f"{Path(sys.argv[0]).name}: {exc} in {sys.executable}; create den3d's environment "
            f"with `make venv` (it makes {python}) and run this with it"
        ) from exc
