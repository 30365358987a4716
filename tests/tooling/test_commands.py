"""tooling/ stays out of the runtime: lazy ``den3d bench|loadtest|evaluate``, extras, packaging."""

from __future__ import annotations

import argparse
import ast
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

import tooling
from service import cli
from tests.support.cli import walk
from tooling import bench, evaluate, loadtest

ROOT = Path(__file__).resolve().parents[2]
TOOLING_ONLY = ("tooling", "matplotlib", "tqdm", "psutil")


def _imported_top_level(code: str) -> set[str]:
    """Top-level packages a fresh interpreter has imported after running ``code``."""
    out = subprocess.run(
        [sys.executable, "-c", f"{code}\nimport sys\nprint(' '.join(sys.modules))"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    ).stdout
    return {name.split(".")[0] for name in out.split()}


def test_building_the_cli_imports_no_tooling_and_no_plotting() -> None:
    loaded = _imported_top_level("import service.cli\nservice.cli.build_parser()")
    assert loaded.isdisjoint(TOOLING_ONLY), loaded & set(TOOLING_ONLY)


def test_den3d_help_imports_no_tooling_module() -> None:
    r = subprocess.run(
        [sys.executable, "-X", "importtime", "-m", "service.cli", "--help"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0 and "bench" in r.stdout and "evaluate" in r.stdout
    names = {
        line.rsplit("|", 1)[-1].strip().split(".")[0]
        for line in r.stderr.splitlines()
        if line.startswith("import time:")
    }
    assert "service" in names and names.isdisjoint(TOOLING_ONLY), names & set(TOOLING_ONLY)


def _imports(path: Path) -> set[str]:
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            found.add(node.module)
    return found


def test_no_runtime_package_imports_tooling() -> None:
    """service/cli/tools.py names the modules in TOOLS and imports them by name when one runs."""
    offenders = [
        f"{path.relative_to(ROOT)}: {name}"
        for package in ("service", "models", "storage")
        for path in sorted((ROOT / package).rglob("*.py"))
        for name in _imports(path)
        if name == "tooling" or name.startswith("tooling.")
    ]
    assert offenders == []
    assert {module for module, _extra, _help in cli.TOOLS.values()} == {
        "tooling.bench",
        "tooling.loadtest",
        "tooling.evaluate",
    }


@pytest.mark.parametrize(
    ("argv", "shown"),
    [
        (
            ["bench", "--help"],
            "{service,recognize,learn,scale,backbone,batch,overload,gate,costs}",
        ),
        (["bench", "recognize", "--help"], "--clients"),
        (["bench", "learn", "-h"], "--milestones"),
        (["loadtest", "--help"], "--robots"),
        (["evaluate", "--help"], "--dataset"),
    ],
)
def test_tool_help_goes_through_den3d(
    argv: list[str], shown: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exit_:
        cli.main(argv)
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    assert shown in out and f"den3d {argv[0]}" in out


def test_a_bad_tool_argument_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        cli.main(["bench", "recognize", "--clients", "0"])
    assert exit_.value.code == 2 and "--clients" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "extra"),
    [(["bench", "service"], "bench"), (["evaluate", "--dataset", "synthetic"], "eval")],
)
def test_a_missing_extra_exits_2_naming_it(
    argv: list[str],
    extra: str,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.setitem(tooling.EXTRAS, extra, ("den3d_no_such_module",))
    with pytest.raises(SystemExit) as exit_:
        cli.main(argv)
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert f"pip install 'den3d[{extra}]'" in err and "den3d_no_such_module" in err


def test_tooling_not_installed_exits_2_naming_the_extra(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(cli.TOOLS, "bench", ("tooling.not_installed", "bench", "x"))
    assert cli.main(["bench", "service"]) == 2
    assert "pip install -e '.[bench]'" in capsys.readouterr().err


def test_the_installed_extras_cover_the_tooling() -> None:
    assert all(not tooling.missing_modules(extra) for extra in tooling.EXTRAS)


def test_every_tool_argument_has_help() -> None:
    parsers = [bench.build_parser()]
    for module in (loadtest, evaluate):
        p = argparse.ArgumentParser()
        module.add_arguments(p)
        parsers.append(p)
    arguments = [a for p in parsers for a in walk(p, "den3d")]
    assert len(arguments) > 50
    assert [f"{path} {a.dest}" for path, a in arguments if not (a.help or "").strip()] == []


def test_evaluate_records_the_den3d_command() -> None:
    assert evaluate.command_line(["--dataset", "coil-20", "--note", "a b"]) == (
        "den3d evaluate --dataset coil-20 --note 'a b'"
    )


def test_tooling_dependencies_are_extras_not_runtime() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    runtime = " ".join(project["dependencies"])
    extras = project["optional-dependencies"]
    for name in ("psutil", "matplotlib", "tqdm"):
        assert name not in runtime
    declared = {
        extra: tuple(req.split(">")[0].split("=")[0] for req in extras[extra])
        for extra in ("bench", "eval")
    }
    assert declared == tooling.EXTRAS
    assert "[dev,bench,eval,otel]" in (ROOT / "Makefile").read_text()


def test_the_image_ships_the_runtime_only() -> None:
    dockerfile = (ROOT / "docker" / "Dockerfile").read_text()
    copies = [line for line in dockerfile.splitlines() if line.startswith("COPY")]
    assert copies and not any("tooling" in line or "tests" in line for line in copies)
    # the runtime dependencies and the optional tracing, read from pyproject.toml
    assert "['dependencies']" in dockerfile and "['otel']" in dockerfile
    # docker/build.sh assembles the build context from the runtime's sources only
    build = (ROOT / "docker" / "build.sh").read_text()
    context = next(line for line in build.splitlines() if "pyproject.toml README.md" in line)
    assert "models storage service clients/python" in context
    assert "tooling" not in context and "tests" not in context
