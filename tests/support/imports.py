"""What a Python source file imports, read from its syntax tree: for the layout checks
(``tests/test_house.py``) and the import graph of ``models``
(``tests/models/test_import_graph.py``).

Every import statement counts, those inside functions and ``TYPE_CHECKING`` blocks included.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def module_of(path: Path) -> str:
    """The dotted name of the module at ``path`` (a package by its own name)."""
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports(path: Path) -> list[tuple[str, str | None]]:
    """Each ``(from, name)`` the module at ``path`` imports: ``import a.b`` gives
    ``("a.b", None)``, ``from a import b`` gives ``("a", "b")`` (relative imports resolved)."""
    module = module_of(path)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    out: list[tuple[str, str | None]] = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out.extend((alias.name, None) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                anchor = ".".join(parts[: len(parts) - node.level + 1])
                base = f"{anchor}.{base}" if base else anchor
            out.extend((base, alias.name) for alias in node.names)
    return out
