"""The operator's CLI: database-bound commands refuse a missing database, help, version, output."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient

from service.cli import build_parser, main
from tests.faults.processes import synthetic_triplet
from tests.service.conftest import ADMIN, b64, run_worker
from tests.support.cli import walk

#: Every command that reads or changes the service's database (never creates it).
DB_COMMANDS = (
    ["models", "list"],
    ["models", "show", "1"],
    ["models", "activate", "1"],
    ["models", "discard", "1"],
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
    """One version: the package's metadata, ``den3d --version`` and ``/openapi.json`` agree."""
    from importlib.metadata import version

    from service import __version__
    from service.api.openapi_export import openapi_document

    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out.strip() == f"den3d {__version__}"
    assert version("den3d") == __version__
    assert openapi_document()["info"]["version"] == __version__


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
        assert "`den3d serve`, `den3d worker` and migrations create a SQLite file" in message
    else:
        assert "no den3d schema" in message
        # den3d makes the tables of a PostgreSQL database, never the database itself.
        assert "on PostgreSQL `createdb NAME` creates the database" in message
        assert "create a SQLite file" not in message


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

    # activate goes through the API's own check (service.runtime.catalog.Catalog.activate).
    code, message = run_cli(["models", "activate", "9"], monkeypatch, database_url)
    assert (code, message) == (1, "den3d: model version 9 not found")
    assert run_cli(["models", "activate", "1"], monkeypatch, database_url) == (0, "")
    assert capsys.readouterr().out.strip() == "active version is now 1"
    assert client.get("/v1/models").json()["active_version"] == 1


# ---------------------------------------------------------------- HTTP client commands (issue 12)
CLI_KEY = "cli-admin-key-000001"
ADMIN_KEY, READ_KEY = "admin-key-0000-0001", "read-key-0000-0001"  # tests/service/conftest.py
NOW = "2026-03-01T12:00:00Z"
CHANGE = {
    "id": 7,
    "kind": "forget_category",
    "category": "coffee mug",
    "target": None,
    "example_ids": [],
    "purge": False,
    "examples_affected": 4,
    "requested_by": "api:admin",
    "created_at": NOW,
    "job_id": "job-1",
    "applied_version": None,
}
JOB = {
    "id": "job-1",
    "kind": "learn",
    "status": "succeeded",
    "base_version": 2,
    "result_version": 3,
    "outcome": "learned",
    "attempts": 1,
    "error": None,
    "message": None,
    "report": None,
    "created_at": NOW,
    "started_at": NOW,
    "finished_at": NOW,
}


class FakeAPI:
    """What the client commands send, and a scripted answer per (method, path)."""

    def __init__(self) -> None:
        self.seen: list[httpx.Request] = []
        self.answers: dict[tuple[str, str], httpx.Response] = {}

    def answer(self, method: str, path: str, status: int = 200, **kw: Any) -> None:
        self.answers[(method, path)] = httpx.Response(status, **kw)

    def handler(self, request: httpx.Request) -> httpx.Response:
        self.seen.append(request)
        path = request.url.raw_path.decode("ascii").partition("?")[0]
        found = self.answers.get((request.method, path))
        if found is None:
            return httpx.Response(
                404, json={"title": "Not Found", "status": 404, "detail": f"no route {path}"}
            )
        return found

    @property
    def last(self) -> tuple[str, str, dict[str, str], Any]:
        r = self.seen[-1]
        body = json.loads(r.content) if r.content else None
        return r.method, r.url.raw_path.decode().partition("?")[0], dict(r.url.params), body


@pytest.fixture
def api(monkeypatch: pytest.MonkeyPatch) -> FakeAPI:
    import service.cli.client as client_module

    fake = FakeAPI()

    class Client(client_module.Den3dClient):
        def __init__(self, url: str | None = None, api_key: str | None = None, **kw: Any) -> None:
            http = httpx.Client(transport=httpx.MockTransport(fake.handler), base_url="http://x")
            super().__init__(url, api_key, http=http, sleep=lambda _s: None, **kw)

    monkeypatch.setattr(client_module, "Den3dClient", Client)
    return fake


def cli(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main([*args, "--key", CLI_KEY])
    out, err = capsys.readouterr()
    assert CLI_KEY not in out + err  # the key is never printed
    return code, out, err


def test_categories_forget_purge_wait(api: FakeAPI, capsys: pytest.CaptureFixture[str]) -> None:
    accepted = {"change": {**CHANGE, "purge": True}, "job": JOB, "replayed": False}
    api.answer("DELETE", "/v1/categories/coffee%20mug", json=accepted)
    code, out, _ = cli(["categories", "forget", "coffee mug", "--purge", "--wait"], capsys)
    assert code == 0
    assert api.last == (
        "DELETE",
        "/v1/categories/coffee%20mug",
        {"purge": "true", "wait": "true"},
        None,
    )
    assert api.seen[-1].headers["Authorization"] == f"Bearer {CLI_KEY}"
    assert out.splitlines() == [
        "change 7: forget category 'coffee mug' (4 examples deleted outright (purge))",
        "  job job-1 succeeded: model v3",
    ]


def test_categories_forget_queued_and_replayed(
    api: FakeAPI, capsys: pytest.CaptureFixture[str]
) -> None:
    api.answer("DELETE", "/v1/categories/mug%2Fcup", 202, json={"change": CHANGE})
    code, out, _ = cli(["categories", "forget", "mug/cup"], capsys)
    assert code == 0 and api.last[2] == {}
    assert "learning job job-1 queued" in out and "tombstoned" in out
    replay = {"change": {**CHANGE, "applied_version": 3}, "replayed": True}
    api.answer("DELETE", "/v1/categories/mug%2Fcup", json=replay)
    code, out, _ = cli(["categories", "forget", "mug/cup"], capsys)
    assert code == 0 and out.startswith("already done: change 7") and "applied by model v3" in out


def test_categories_rename_and_merge(api: FakeAPI, capsys: pytest.CaptureFixture[str]) -> None:
    renamed = {**CHANGE, "kind": "rename", "category": "mug", "target": "cup"}
    api.answer("PATCH", "/v1/categories/mug", 202, json={"change": renamed})
    code, out, _ = cli(["categories", "rename", "mug", "cup", "--wait"], capsys)
    assert code == 0
    assert api.last == ("PATCH", "/v1/categories/mug", {"wait": "true"}, {"name": "cup"})
    assert out.startswith("change 7: rename 'mug' to 'cup' (4 examples)")

    merged = {**CHANGE, "kind": "merge", "category": "tea cup", "target": "cup"}
    api.answer("POST", "/v1/categories/tea%20cup/merge", 202, json={"change": merged})
    code, out, _ = cli(["categories", "merge", "tea cup", "cup"], capsys)
    assert code == 0 and api.last[3] == {"into": "cup"}
    assert out.startswith("change 7: merge 'tea cup' into 'cup'")


def test_a_refused_change_prints_the_servers_detail(
    api: FakeAPI, capsys: pytest.CaptureFixture[str]
) -> None:
    detail = "a category named 'cup' exists: merge 'mug' into it instead"
    api.answer(
        "PATCH",
        "/v1/categories/mug",
        409,
        json={"title": "Conflict", "status": 409, "detail": detail},
    )
    code, out, err = cli(["categories", "rename", "mug", "cup"], capsys)
    target, refused = err.strip().splitlines()
    assert (code, out) == (1, "") and refused == f"den3d: 409 Conflict: {detail}"
    assert target == "den3d: server http://127.0.0.1:8000 (from default)"
    code, out, err = cli(["categories", "rename", "mug", "cup", "--json"], capsys)
    assert code == 1 and json.loads(err.partition("\n")[2])["detail"] == detail
    code, _, err = cli(["categories", "forget", "nothing"], capsys)
    assert code == 1 and "404" in err and "no route /v1/categories/nothing" in err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["categories", "forget", " "], "den3d categories forget: NAME must not be empty"),
        (["categories", "rename", "mug", ""], "den3d categories rename: NEW must not be empty"),
        (["categories", "merge", "mug", "mug"], "cannot merge 'mug' into itself"),
        (["categories", "examples", "mug", "--limit", "0"], "--limit must be >= 1"),
        (["examples", "forget", ""], "den3d examples forget: ID must not be empty"),
        (["examples", "forget-correction", ""], "RECOGNITION_ID must not be empty"),
        (["changes", "--limit", "0"], "--limit must be at least 1"),
        (["recognitions", "--limit", "-1"], "--limit must be at least 1"),
    ],
)
def test_bad_arguments_are_usage_errors_sent_nowhere(
    args: list[str], message: str, api: FakeAPI, capsys: pytest.CaptureFixture[str]
) -> None:
    code, out, err = cli(args, capsys)
    assert code == 2 and out == "" and message in err
    assert api.seen == []


def test_category_examples_and_their_views(
    api: FakeAPI, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    listed = {
        "category": "mug",
        "total": 12,
        "examples": [
            {
                "id": "ex-1",
                "source": "teach",
                "held_out": False,
                "created_at": NOW,
                "learned_version": 2,
                "views_url": "/v1/examples/ex-1/views.png",
            },
            {
                "id": "ex-2",
                "source": "correct",
                "held_out": True,
                "created_at": NOW,
                "learned_version": None,
                "recognition_id": "rec-9",
            },
        ],
    }
    api.answer("GET", "/v1/categories/mug/examples", json=listed)
    code, out, _ = cli(["categories", "examples", "mug", "--limit", "2", "--offset", "4"], capsys)
    assert code == 0 and api.last[2] == {"limit": "2", "offset": "4"}
    lines = out.splitlines()
    assert lines[0] == "'mug': 12 stored examples (showing 5-6)"
    assert lines[1].split()[:4] == ["ex-1", "teach", "train", "learned=v2"]
    assert lines[2].split()[:4] == ["ex-2", "correct", "held-out", "learned=-"]
    assert lines[2].endswith("from recognition rec-9")
    code, out, _ = cli(["categories", "examples", "mug", "--json"], capsys)
    assert code == 0 and json.loads(out)["total"] == 12

    png = b"\x89PNG\r\n\x1a\nfake"
    api.answer("GET", "/v1/examples/ex-1/views.png", content=png)
    target = tmp_path / "ex-1.png"
    code, out, _ = cli(["examples", "views", "ex-1", "-o", str(target)], capsys)
    assert code == 0 and target.read_bytes() == png and str(target) in out
    code, _, err = cli(["examples", "views", "ex-1", "-o", str(tmp_path / "no" / "x.png")], capsys)
    assert code == 2 and "No such file or directory" in err


def test_examples_forget_and_forget_correction(
    api: FakeAPI, capsys: pytest.CaptureFixture[str]
) -> None:
    forgot = {**CHANGE, "kind": "forget_examples", "example_ids": ["ex-1"], "examples_affected": 1}
    api.answer("DELETE", "/v1/examples/ex-1", 202, json={"change": forgot})
    code, out, _ = cli(["examples", "forget", "ex-1", "--purge"], capsys)
    assert code == 0 and api.last[:3] == ("DELETE", "/v1/examples/ex-1", {"purge": "true"})
    assert out.startswith("change 7: forget 1 example of 'coffee mug' (1 example tombstoned)")
    api.answer("DELETE", "/v1/recognitions/rec-9/correction", json={"change": forgot, "job": JOB})
    code, out, _ = cli(["examples", "forget-correction", "rec-9", "--wait"], capsys)
    assert code == 0 and api.last[:3] == (
        "DELETE",
        "/v1/recognitions/rec-9/correction",
        {"wait": "true"},
    )
    assert "job job-1 succeeded: model v3" in out


def test_changes_and_recognitions_lists(api: FakeAPI, capsys: pytest.CaptureFixture[str]) -> None:
    renamed = {**CHANGE, "id": 8, "kind": "rename", "target": "cup", "applied_version": 4}
    api.answer("GET", "/v1/changes", json={"changes": [renamed, CHANGE]})
    code, out, _ = cli(["changes", "--limit", "5"], capsys)
    assert code == 0 and api.last[2] == {"limit": "5"}
    first, second = out.splitlines()
    assert first.startswith("#8 ") and "rename 'coffee mug' to 'cup'" in first
    assert first.endswith("applied=v4") and second.endswith("applied=pending")
    code, out, _ = cli(["changes", "--json"], capsys)
    assert [c["id"] for c in json.loads(out)["changes"]] == [8, 7]
    api.answer("GET", "/v1/changes", json={"changes": []})
    assert cli(["changes"], capsys)[1].startswith("no changes yet")

    recent = {
        "recognitions": [
            {
                "id": "rec-9",
                "label": "mug",
                "confidence": 0.912,
                "known": False,
                "model_version": 2,
                "created_at": NOW,
                "views_url": "/v1/recognitions/rec-9/views.png",
            }
        ]
    }
    api.answer("GET", "/v1/recognitions", json=recent)
    code, out, _ = cli(["recognitions"], capsys)
    assert code == 0 and api.last[2] == {"limit": "50"}
    assert out.split()[:5] == ["rec-9", "'mug'", "confidence=0.91", "unknown", "model=v2"]
    code, out, _ = cli(["recognitions", "--json"], capsys)
    assert json.loads(out)["recognitions"][0]["id"] == "rec-9"


def test_an_unreachable_server_exits_3(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["changes", "--url", "http://127.0.0.1:9", "--key", CLI_KEY, "--timeout", "2"])
    _, err = capsys.readouterr()
    assert code == 3 and "cannot reach the server" in err and CLI_KEY not in err


def test_client_commands_against_the_real_routes(
    make_client: Callable[..., TestClient],
    database_url: str,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """The HTTP commands through the app's own routes (in process), and models discard."""
    import service.cli.client as client_module

    client = make_client(promotion_policy="manual")
    for label, category in (("ellipse", 0), ("rectangle", 1), ("triangle", 2)):
        views = [{"views": b64(synthetic_triplet(category, v))} for v in range(3)]
        body = {"label": label, "examples": views}
        assert client.post("/v1/teach", json=body, headers=ADMIN).status_code == 202
        run_worker(client)
    models = client.get("/v1/models", headers=ADMIN).json()
    assert models["active_version"] == 1 and models["versions"][0]["decision"] == "candidate"

    class InProcess(client_module.Den3dClient):
        def __init__(self, url: str | None = None, api_key: str | None = None, **kw: Any) -> None:
            super().__init__(url, api_key, http=client, **kw)

    monkeypatch.setattr(client_module, "Den3dClient", InProcess)
    capsys.readouterr()

    def den3d(*args: str, key: str = ADMIN_KEY) -> tuple[int, str, str]:
        code = main([*args, "--key", key])
        out, err = capsys.readouterr()
        assert key not in out + err
        return code, out, err

    code, out, _ = den3d("categories", "list")
    assert code == 0 and [line.split()[0] for line in out.splitlines()] == [
        "ellipse",
        "rectangle",
        "triangle",
    ]
    code, out, err = den3d("categories", "forget", "triangle", key=READ_KEY)
    assert code == 1 and "403" in err and "admin" in err
    code, out, _ = den3d("categories", "rename", "rectangle", "square")
    assert code == 0 and out.startswith("change 1: rename 'rectangle' to 'square' (3 examples)")
    code, _, err = den3d("categories", "rename", "ellipse", "square")
    assert code == 1 and err.splitlines()[1].startswith("den3d: 409 ")
    code, out, _ = den3d("categories", "examples", "ellipse")
    assert code == 0 and out.startswith("'ellipse': 3 stored examples (showing 1-3)")
    example_id = out.splitlines()[1].split()[0]
    code, out, _ = den3d("examples", "forget", example_id, "--json")
    assert code == 0 and json.loads(out)["change"]["example_ids"] == [example_id]
    code, _, err = den3d("examples", "forget-correction", "no-such-recognition")
    assert code == 1 and "404" in err
    code, out, _ = den3d("changes")
    assert code == 0 and [line.split()[0] for line in out.splitlines()] == ["#2", "#1"]
    code, out, _ = den3d("recognitions")
    assert (code, out.strip()) == (0, "no recognitions kept yet")

    # models discard: database-direct, like activate (service.runtime.catalog.Catalog.discard).
    assert run_cli(["models", "discard", "2"], monkeypatch, database_url) == (0, "")
    assert capsys.readouterr().out.startswith("v2 is discarded")
    assert client.get("/v1/models/2", headers=ADMIN).json()["decision"] == "discarded"
    code, message = run_cli(["models", "discard", "1"], monkeypatch, database_url)
    assert code == 1 and "version 1 is active" in message
    code, message = run_cli(["models", "discard", "9"], monkeypatch, database_url)
    assert (code, message) == (1, "den3d: model version 9 not found")
    assert run_cli(["models", "list"], monkeypatch, database_url) == (0, "")
    assert "decision=discarded" in capsys.readouterr().out
    # models pin / unpin: database-direct too (service.runtime.catalog.Catalog.pin).
    assert run_cli(["models", "pin", "2"], monkeypatch, database_url) == (0, "")
    assert capsys.readouterr().out.startswith("v2 is pinned")
    assert client.get("/v1/models/2", headers=ADMIN).json()["pinned"] is True
    assert run_cli(["models", "unpin", "2"], monkeypatch, database_url) == (0, "")
    assert client.get("/v1/models/2", headers=ADMIN).json()["pinned"] is False
    code, message = run_cli(["models", "pin", "9"], monkeypatch, database_url)
    assert (code, message) == (1, "den3d: model version 9 not found")


# ------------------------------------------------ which deployment a command touches
def in_process_client(monkeypatch: pytest.MonkeyPatch, client: TestClient) -> list[str]:
    """Route the CLI's HTTP client to ``client``; returns the URLs it was built for."""
    import service.cli.client as client_module

    urls: list[str] = []

    class InProcess(client_module.Den3dClient):
        def __init__(self, url: str | None = None, api_key: str | None = None, **kw: Any) -> None:
            urls.append(str(url))
            super().__init__(url, api_key, http=client, **kw)

    monkeypatch.setattr(client_module, "Den3dClient", InProcess)
    return urls


def test_models_and_jobs_over_http_with_a_key(
    make_client: Callable[..., TestClient],
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """With DEN3D_URL (or --url) ``models`` and ``jobs`` use the API, no database credentials:
    the same lines as on the database, the key's role checked, the server named on stderr."""
    client = make_client(promotion_policy="manual")
    for label, category in (("ellipse", 0), ("rectangle", 1), ("triangle", 2)):
        views = [{"views": b64(synthetic_triplet(category, v))} for v in range(3)]
        body = {"label": label, "examples": views}
        assert client.post("/v1/teach", json=body, headers=ADMIN).status_code == 202
        run_worker(client)
    urls = in_process_client(monkeypatch, client)
    monkeypatch.delenv("DEN3D_DATABASE_URL", raising=False)
    monkeypatch.setenv("DEN3D_URL", "http://fleet-b.example:8000")
    capsys.readouterr()

    def den3d(*args: str, key: str = ADMIN_KEY) -> tuple[int, str, str]:
        code = main([*args, "--key", key])
        out, err = capsys.readouterr()
        assert key not in out + err
        assert err.splitlines()[0] == "den3d: server http://fleet-b.example:8000 (from DEN3D_URL)"
        return code, out, err

    code, out, _ = den3d("models", "list", key=READ_KEY)
    assert code == 0 and [line.split()[:2] for line in out.splitlines()] == [
        ["v2", "parent=1"],
        ["*", "v1"],
    ]
    assert "decision=candidate" in out.splitlines()[0]
    assert urls[-1] == "http://fleet-b.example:8000"
    code, out, _ = den3d("models", "show", "2", key=READ_KEY)
    assert code == 0 and "categories: ['ellipse', 'rectangle', 'triangle']" in out
    code, _, err = den3d("models", "activate", "2", key=READ_KEY)
    assert code == 1 and "403" in err and "admin" in err
    code, out, _ = den3d("models", "pin", "2")
    assert (code, out.strip()) == (0, "v2 is pinned: its weights are kept")
    assert client.get("/v1/models/2", headers=ADMIN).json()["pinned"] is True
    code, out, _ = den3d("models", "unpin", "2")
    assert (code, out.strip()) == (0, "v2 is unpinned")
    code, out, _ = den3d("models", "activate", "2")
    assert (code, out.strip()) == (0, "active version is now 2")
    assert client.get("/v1/models", headers=ADMIN).json()["active_version"] == 2
    code, _, err = den3d("models", "discard", "2")
    assert code == 1 and "409" in err and "version 2 is active" in err
    code, out, _ = den3d("models", "discard", "1")
    assert code == 0 and out.startswith("v1 is discarded")
    code, _, err = den3d("models", "show", "9")
    assert code == 1 and "404" in err and "model version 9 not found" in err
    code, out, _ = den3d("models", "list", "--json", key=READ_KEY)
    assert [(r["version"], r["active"]) for r in json.loads(out)] == [(2, True), (1, False)]

    code, out, _ = den3d("jobs", "list", key=READ_KEY)
    jobs = out.splitlines()
    assert code == 0 and len(jobs) == 3 and "result=v2" in jobs[0]
    job_id = jobs[0].split()[0]
    code, out, _ = den3d("jobs", "show", job_id, key=READ_KEY)
    assert code == 0 and f"id: {job_id}" in out and "result_version: 2" in out
    code, out, _ = den3d("jobs", "show", job_id, "--json", key=READ_KEY)
    assert json.loads(out)["result_version"] == 2
    code, _, err = den3d("jobs", "show", "no-such-job", key=READ_KEY)
    assert code == 1 and "404" in err


def test_jobs_show_on_the_database(
    make_client: Callable[..., TestClient],
    database_url: str,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    client = make_client(api_keys="")
    teach(client, "ellipse", 0)
    job_id = client.get("/v1/jobs").json()["jobs"][0]["id"]
    capsys.readouterr()
    assert run_cli(["jobs", "show", job_id], monkeypatch, database_url) == (0, "")
    out, err = capsys.readouterr()
    assert f"id: {job_id}" in out and "outcome: waiting_for_second_category" in out
    assert err.startswith("den3d: database ") and "(from DEN3D_DATABASE_URL)" in err
    code, message = run_cli(["jobs", "show", "no-such-job"], monkeypatch, database_url)
    assert (code, message) == (1, "den3d: job no-such-job not found")
    code, message = run_cli(["jobs", "show"], monkeypatch, database_url)
    assert code == 1 and "needs a job ID" in message


def test_the_database_target_is_printed_with_its_password_masked(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    url = "postgresql+psycopg://den3d:Sup3rSecretPassw0rd@127.0.0.1:9/den3d?connect_timeout=2"
    monkeypatch.delenv("DEN3D_URL", raising=False)
    monkeypatch.delenv("DEN3D_DATABASE_URL", raising=False)
    with pytest.raises(SystemExit):
        main(["models", "list", "--database-url", url])
    err = capsys.readouterr().err
    assert err.splitlines()[0] == (
        "den3d: database postgresql+psycopg://den3d:***@127.0.0.1:9/den3d?connect_timeout=2 "
        "(from --database-url)"
    )
    assert "Sup3rSecretPassw0rd" not in err


def test_the_server_target_is_printed_with_its_password_masked(
    capsys: pytest.CaptureFixture[str],
) -> None:
    code = main(
        ["changes", "--url", "http://ops:Sup3rSecretPassw0rd@127.0.0.1:9", "--timeout", "2"]
    )
    err = capsys.readouterr().err
    assert code == 3
    assert err.splitlines()[0] == "den3d: server http://ops:***@127.0.0.1:9 (from --url)"
    assert "Sup3rSecretPassw0rd" not in err.splitlines()[0]


@pytest.mark.parametrize("command", [["models", "list"], ["jobs", "list"]], ids=" ".join)
def test_two_deployments_named_at_once_are_refused(
    command: list[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """DEN3D_URL and DEN3D_DATABASE_URL both set may be two fleets: say which, never guess."""
    monkeypatch.setenv("DEN3D_URL", "http://fleet-b.example:8000")
    code, message = run_cli(command, monkeypatch, "sqlite:///./var/den3d.db")
    assert code == 1 and "pass --url or --database-url" in message
    code, message = run_cli(
        [*command, "--url", "http://a:1", "--database-url", "sqlite://"],
        monkeypatch,
        "sqlite://",
    )
    assert code == 1 and "not both" in message


def test_the_database_option_wins_over_the_server_variable(
    make_client: Callable[..., TestClient],
    database_url: str,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    client = make_client(api_keys="")
    teach(client, "ellipse", 0)
    teach(client, "rectangle", 1)
    monkeypatch.setenv("DEN3D_URL", "http://127.0.0.1:9")  # nothing listens there
    monkeypatch.delenv("DEN3D_DATABASE_URL", raising=False)
    capsys.readouterr()
    assert main(["models", "list", "--database-url", database_url]) == 0
    out, err = capsys.readouterr()
    assert out.split()[:2] == ["*", "v1"] and "(from --database-url)" in err


def test_correct_sends_the_recognition_and_label(
    api: FakeAPI, capsys: pytest.CaptureFixture[str]
) -> None:
    """``den3d correct`` was an invalid choice: it is POST /v1/correct."""
    taught = {"job_id": "job-1", "category": "mug", "examples_stored": 1, "job": JOB}
    api.answer("POST", "/v1/correct", json=taught)
    code, out, _ = cli(["correct", "rec-9", "mug", "--wait"], capsys)
    assert code == 0
    assert api.last == (
        "POST",
        "/v1/correct",
        {"wait": "true"},
        {"recognition_id": "rec-9", "label": "mug"},
    )
    assert out.strip() == "stored 1 example of 'mug'; job job-1 succeeded: model v3 is active"
    code, _, err = cli(["correct", "rec-9", " "], capsys)
    assert code == 2 and "LABEL must not be empty" in err


# ------------------------------------------------ fleet start-up on a PostgreSQL never created
def missing_pg_database_url() -> str:
    """A URL of the local PostgreSQL naming a database that does not exist, with a password."""
    import uuid

    from sqlalchemy.engine import make_url

    from tests.support.db import pg_admin_url, pg_required, pg_unavailable_reason

    admin = pg_admin_url()
    reason = pg_unavailable_reason(admin)
    if reason is not None:
        if pg_required():
            pytest.fail(reason)
        pytest.skip(reason)
    missing = f"den3d_never_created_{uuid.uuid4().hex[:8]}"
    url = make_url(admin).set(database=missing, password="Sup3rSecretPassw0rd")
    return url.render_as_string(hide_password=False)


@pytest.mark.parametrize(
    "command",
    [["worker", "--once"], ["serve", "--no-worker", "--port", "8"], ["serve", "--port", "8"]],
    ids=" ".join,
)
def test_fleet_start_up_on_a_database_that_does_not_exist(command: list[str]) -> None:
    """The API server and the worker, as an operator starts them, against the real local
    PostgreSQL: one line naming the URL (password masked) and ``createdb NAME``, status 1."""
    from sqlalchemy.engine import make_url

    url = missing_pg_database_url()
    parsed = make_url(url)
    name, host, port, user = parsed.database, parsed.host, parsed.port or 5432, parsed.username
    env = {
        **{k: v for k, v in os.environ.items() if not k.startswith("DEN3D_")},
        "DEN3D_DATABASE_URL": url,
    }
    done = subprocess.run(
        [sys.executable, "-m", "service.cli", *command],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    lines = (done.stdout + done.stderr).strip().splitlines()
    assert done.returncode == 1, lines
    assert len(lines) == 1, lines
    (line,) = lines
    assert line.startswith(f"den3d {command[0]}: database postgresql+psycopg://")
    assert "does not exist" in line and f"createdb -h {host} -p {port} -U {user} {name}" in line
    assert f":***@{host}:{port}/{name}" in line
    assert "Sup3rSecretPassw0rd" not in line


def test_invalid_settings_name_the_environment_variable(monkeypatch: pytest.MonkeyPatch) -> None:
    """What an operator sets is DEN3D_VIEW_FUSION, not the field ``view_fusion``."""
    monkeypatch.setenv("DEN3D_VIEW_FUSION", "bogus")
    monkeypatch.setenv("DEN3D_MIN_CLOUD_POINTS", "5000")
    monkeypatch.setenv("DEN3D_MAX_CLOUD_POINTS", "100")
    code, message = run_cli(["models", "list"], monkeypatch, "sqlite://")
    assert code == 1 and message.startswith("den3d: invalid settings:")
    problems = message.splitlines()[1:]
    assert problems[0].startswith("  DEN3D_VIEW_FUSION: Input should be 'stacked'")
    assert "view_fusion" not in message and "bogus" not in message
    monkeypatch.delenv("DEN3D_VIEW_FUSION")
    code, message = run_cli(["models", "list"], monkeypatch, "sqlite://")
    assert message.splitlines()[1] == (
        "  DEN3D_MIN_CLOUD_POINTS must not exceed DEN3D_MAX_CLOUD_POINTS"
    )
