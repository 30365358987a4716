"""The modules of ``models`` import one another without cycles (that ``models`` never imports
``storage`` or ``service`` is one of the layout's rules, in ``tests/test_house.py``).

Every import statement counts, those inside functions and ``TYPE_CHECKING`` blocks included.
An import names the most specific module it loads: ``from models.den import phases`` the
module ``models.den.phases``, ``from models.den import DenHead`` the package ``models.den``
(the parent packages Python loads on the way are not counted).
"""

from __future__ import annotations

from pathlib import Path

from tests.support.imports import ROOT, imports, module_of


def module_files() -> dict[str, Path]:
    """Every module of ``models`` by dotted name (a package by its own name)."""
    return {module_of(path): path for path in sorted((ROOT / "models").rglob("*.py"))}


def import_graph() -> dict[str, set[str]]:
    """Module -> the modules of ``models`` it imports, itself left out."""
    files = module_files()
    graph: dict[str, set[str]] = {}
    for module, path in files.items():
        edges: set[str] = set()
        for base, name in imports(path):
            if name is not None and f"{base}.{name}" in files:
                edges.add(f"{base}.{name}")
                continue
            # The longest prefix that is a module of ``models`` (``import models.den.head``).
            parts = base.split(".")
            for n in range(len(parts), 0, -1):
                if ".".join(parts[:n]) in files:
                    edges.add(".".join(parts[:n]))
                    break
        graph[module] = edges - {module}
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``graph`` (first module repeated at the end), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return [*path[path.index(nxt) :], nxt]
            if nxt not in state and (cycle := visit(nxt)) is not None:
                return cycle
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)) is not None:
            return cycle
    return None


def test_the_modules_of_models_import_each_other_without_a_cycle() -> None:
    graph = import_graph()
    assert "models.den.head" in graph and "models.den.phases" in graph["models.den.head"]
    assert find_cycle(graph) is None, " -> ".join(find_cycle(graph) or [])


def test_the_cycle_finder_finds_a_two_way_import() -> None:
    assert find_cycle({"a": {"b"}, "b": {"a"}}) == ["a", "b", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None
