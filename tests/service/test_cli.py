"""The operator's CLI: database-bound commands refuse a missing database, help, version, output."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from service.cli import build_parser, main
from tests.faults.processes import synthetic_triplet
from tests.service.conftest import b64, run_worker

#: Every command that reads or changes the service's database (never creates it).
DB_COMMANDS = (
    ["models", "list"],
    ["models", "show", "1"],
    ["models", "activate", "1"],
    ["jobs", "list"],
    ["reembed"],
)


def run_cli(args: list[str], monkeypatch: pytest.MonkeyPatch, database_url: str) -> tuple[int, str]:
    """``den3d ARGS`` in this process against ``database_url``: (exit status, stdout+stderr)."""
    monkeypatch.setenv("DEN3D_DATABASE_URL", database_url)
    try:
        code: int | str | None = main(args)
    except SystemExit as exit_:
        code = exit_.code
    if isinstance(code, str):  # SystemExit("message"): printed to stderr, status 1
        return 1, code
    return int(code or 0), ""


def walk(parser: argparse.ArgumentParser, path: str) -> Iterator[tuple[str, argparse.Action]]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from walk(sub, f"{path} {name}")
        elif not isinstance(action, argparse._HelpAction):
            yield path, action


def test_every_argument_of_every_command_has_help() -> None:
    arguments = list(walk(build_parser(), "den3d"))
    # The walk really reached the subcommands (bench/loadtest/evaluate parse their own
    # arguments in tooling/: tests/tooling/test_commands.py walks those).
    assert len(arguments) > 25
    missing = [
        f"{path} {'/'.join(a.option_strings) or a.dest}"
        for path, a in arguments
        if not (a.help or "").strip()
    ]
    assert missing == []


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    from importlib.metadata import version

    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out.strip() == f"den3d {version('den3d')}"


@pytest.mark.parametrize("args", DB_COMMANDS, ids=" ".join)
def test_a_database_that_was_never_created_is_refused(
    args: list[str], database_url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """SQLite: no file (and none is created). PostgreSQL: a database without the den3d schema."""
    code, message = run_cli(args, monkeypatch, database_url)
    assert code != 0
    if database_url.startswith("sqlite"):
        path = Path(database_url.removeprefix("sqlite:///"))
        assert "does not exist" in message and str(path) in message
        assert not path.exists()
    else:
        assert "no den3d schema" in message
    assert "only `den3d serve`, `den3d worker` and migrations create one" in message


def test_an_unreachable_database_is_named_with_its_password_masked(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    url = "postgresql+psycopg://den3d:Sup3rSecretPassw0rd@127.0.0.1:9/den3d?connect_timeout=2"
    code, message = run_cli(["jobs", "list"], monkeypatch, url)
    assert code != 0
    assert "postgresql+psycopg://den3d:***@127.0.0.1:9/den3d" in message
    assert "Sup3rSecretPassw0rd" not in message


@pytest.mark.parametrize(
    "url",
    [
        "mysql://den3d:Sup3rSecretPassw0rd@db/den3d",
        "postgresql+psycopg//den3d:Sup3rSecretPassw0rd@db/den3d",
    ],
)
def test_a_url_den3d_cannot_use_is_refused_without_repeating_it(
    url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    code, message = run_cli(["models", "list"], monkeypatch, url)
    assert code == 1 and "URL" in message
    assert "Sup3rSecretPassw0rd" not in message


def test_the_default_url_in_another_directory_creates_nothing(tmp_path: Path) -> None:
    """As an operator runs it: the real command line, the default URL, a stray directory."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("DEN3D_")}
    for args in DB_COMMANDS:
        done = subprocess.run(
            [sys.executable, "-m", "service.cli", *args],
            cwd=tmp_path,
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert done.returncode != 0, args
        assert "no database at sqlite:///./var/den3d.db" in done.stderr, done.stderr
    assert list(tmp_path.iterdir()) == []


def test_listing_does_not_load_torch(tmp_path: Path) -> None:
    """``models list`` / ``jobs list`` only read rows: no torch import, no backbone (was ~7 s)."""
    from storage.db import run_migrations

    url = f"sqlite:///{tmp_path / 'den3d.db'}"
    run_migrations(url)
    probe = (
        "import sys\n"
        "from service.cli import main\n"
        "main(['models', 'list']); main(['jobs', 'list'])\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
    )
    env = {
        **{k: v for k, v in os.environ.items() if not k.startswith("DEN3D_")},
        "DEN3D_DATABASE_URL": url,
    }
    done = subprocess.run(
        [sys.executable, "-c", probe], env=env, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert "no model versions yet" in done.stdout


def teach(client: TestClient, label: str, category: int) -> None:
    body = {
        "label": label,
        "examples": [{"views": b64(synthetic_triplet(category, v))} for v in range(3)],
    }
    assert client.post("/v1/teach", json=body).status_code == 202
    run_worker(client)


def test_models_and_jobs_on_a_service_database(
    make_client: Callable[..., TestClient],
    database_url: str,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    client = make_client(api_keys="")  # open on loopback: this test is about the CLI
    teach(client, "ellipse", 0)  # the first category: the job succeeds, no version yet
    teach(client, "rectangle", 1)  # v1
    teach(client, "triangle", 2)  # v2
    capsys.readouterr()

    assert run_cli(["models", "list"], monkeypatch, database_url) == (0, "")
    listed = capsys.readouterr().out.splitlines()
    assert [line.split()[:2] for line in listed] == [["*", "v2"], ["v1", "parent=None"]]

    assert run_cli(["jobs", "list"], monkeypatch, database_url) == (0, "")
    jobs = capsys.readouterr().out
    assert "vNone" not in jobs
    assert [("result=v2" in j, "result=v1" in j, "result=-" in j) for j in jobs.splitlines()] == [
        (True, False, False),
        (False, True, False),
        (False, False, True),
    ]

    assert run_cli(["models", "show", "2"], monkeypatch, database_url) == (0, "")
    assert "categories: ['ellipse', 'rectangle', 'triangle']" in capsys.readouterr().out

    # activate goes through the API's own check (service.catalog.Catalog.activate).
    code, message = run_cli(["models", "activate", "9"], monkeypatch, database_url)
    assert (code, message) == (1, "den3d: model version 9 not found")
    assert run_cli(["models", "activate", "1"], monkeypatch, database_url) == (0, "")
    assert capsys.readouterr().out.strip() == "active version is now 1"
    assert client.get("/v1/models").json()["active_version"] == 1
