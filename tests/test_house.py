"""The layout's rules, checked on the source tree (docs/layout.md describes the house).

* The design card's top level exists: ``pyproject.toml``, ``service/``, ``models/``,
  ``storage/``, ``docker/``, ``tests/``, ``openapi.yaml``.
* Imports run one way: ``models`` imports neither ``storage`` nor ``service``, ``storage``
  never imports ``service``, and nothing in ``service`` below the API (the runtime, learning,
  security, observability and the top-level modules) imports ``service.api`` or
  ``service.cli``.
* ``service/`` keeps at most 12 modules at its top level; its routers are one per resource.
* Routers take what they need from ``service.api.deps``, never from ``request.app.state``.
* No test module imports another (shared helpers live in ``tests/support``), and no script
  under ``docs/`` imports ``tests``.
* No function is over 80 lines, outside the Alembic migrations.

Every import statement counts, those inside functions and ``TYPE_CHECKING`` blocks included.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.support.imports import ROOT, imports

MAX_TOP_LEVEL_SERVICE_MODULES = 12
MAX_FUNCTION_LINES = 80
ROUTERS = {
    "recognitions",
    "categories",
    "examples",
    "versions",
    "jobs",
    "changes",
    "health",
    "ui",
    "docs",
}
#: Every folder with Python in it (the migrations are left out by path).
SOURCE_FOLDERS = (
    "service",
    "models",
    "storage",
    "tooling",
    "tests",
    "clients",
    "examples",
    "docs",
    "docker",
    "ops",
)
#: Packages of ``service`` that sit under the API and the command line.
BELOW_THE_API = ("runtime", "learning", "security", "observability")


def python_files(*folders: str) -> Iterator[Path]:
    """The tracked kind of source: hidden folders (build contexts, caches) are left out."""
    for folder in folders:
        for path in sorted((ROOT / folder).rglob("*.py")):
            if not any(part.startswith(".") for part in path.relative_to(ROOT).parts):
                yield path


def imported(path: Path) -> set[str]:
    """Every module name ``path`` imports (``from a import b`` gives ``a`` and ``a.b``)."""
    out: set[str] = set()
    for base, name in imports(path):
        out.add(base)
        if name is not None:
            out.add(f"{base}.{name}")
    return out


def within(name: str, package: str) -> bool:
    return name == package or name.startswith(package + ".")


def violations(folders: tuple[str, ...], forbidden: tuple[str, ...]) -> list[str]:
    found = []
    for path in python_files(*folders):
        for name in sorted(imported(path)):
            if any(within(name, f) for f in forbidden):
                found.append(f"{path.relative_to(ROOT)} imports {name}")
    return found


def test_the_design_cards_top_level_is_there() -> None:
    for name in ("pyproject.toml", "openapi.yaml"):
        assert (ROOT / name).is_file(), name
    for name in ("service", "models", "storage", "docker", "tests"):
        assert (ROOT / name).is_dir(), name


@pytest.mark.parametrize(
    ("folders", "forbidden"),
    [
        (("models",), ("storage", "service")),
        (("storage",), ("service", "models")),
    ],
)
def test_imports_run_one_way(folders: tuple[str, ...], forbidden: tuple[str, ...]) -> None:
    assert violations(folders, forbidden) == []


def test_nothing_below_the_api_imports_it() -> None:
    below = tuple(f"service/{p}" for p in BELOW_THE_API)
    found = violations(below, ("service.api", "service.cli"))
    for path in sorted((ROOT / "service").glob("*.py")):
        found += [
            f"{path.relative_to(ROOT)} imports {name}"
            for name in sorted(imported(path))
            if within(name, "service.api") or within(name, "service.cli")
        ]
    assert found == []


def test_service_is_grouped_by_role() -> None:
    top = sorted(p.name for p in (ROOT / "service").glob("*.py"))
    assert len(top) <= MAX_TOP_LEVEL_SERVICE_MODULES, top
    packages = {p.name for p in (ROOT / "service").iterdir() if (p / "__init__.py").is_file()}
    assert {"api", "cli", *BELOW_THE_API} <= packages


def test_routers_are_one_per_resource_and_read_only_deps() -> None:
    folder = ROOT / "service" / "api" / "routers"
    modules = {p.stem for p in folder.glob("*.py")} - {"__init__", "common"}
    assert modules == ROUTERS
    readers = [p.name for p in folder.glob("*.py") if "app.state" in p.read_text(encoding="utf-8")]
    assert readers == []


def test_no_test_module_imports_another() -> None:
    found = []
    for path in python_files("tests"):
        for name in sorted(imported(path)):
            if within(name, "tests") and name.rpartition(".")[2].startswith("test_"):
                found.append(f"{path.relative_to(ROOT)} imports {name}")
    assert found == []


def test_no_docs_script_imports_tests() -> None:
    assert violations(("docs",), ("tests",)) == []


def long_functions() -> list[str]:
    found = []
    for path in python_files(*SOURCE_FOLDERS):
        rel = path.relative_to(ROOT)
        if "migrations" in rel.parts:
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                assert node.end_lineno is not None
                lines = node.end_lineno - node.lineno + 1
                if lines > MAX_FUNCTION_LINES:
                    found.append(f"{rel}:{node.lineno} {node.name} ({lines} lines)")
    return found


def test_no_function_is_over_80_lines() -> None:
    assert long_functions() == []
