"""``den3d backup`` / ``den3d restore``: a backup taken while teaching restores into a fresh
database that holds every version, example and change it saw and gives the same answers."""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from service.cli import main
from service.cli.backup import PG_DUMP_MAGIC, SQLITE_MAGIC
from storage.db import normalise_url
from tests.faults.processes import synthetic_triplet
from tests.service.conftest import READ, TEACH, multipart, run_worker, teach_synthetic
from tests.support.db import create_pg_database, drop_pg_database, pg_admin_url, sqlite_url


def _total_examples(client: TestClient) -> int:
    r = client.get("/v1/categories", headers=READ)
    assert r.status_code == 200, r.text
    return sum(int(c["example_count"]) for c in r.json()["categories"])


def _changes(client: TestClient) -> list[dict[str, Any]]:
    r = client.get("/v1/changes", params={"limit": 500}, headers=READ)
    assert r.status_code == 200, r.text
    return list(r.json()["changes"])


def _answers(client: TestClient) -> list[tuple[str, bool, int]]:
    out = []
    for category in range(3):
        r = client.post(
            "/v1/recognize", files=multipart(synthetic_triplet(category, 7)), headers=READ
        )
        assert r.status_code == 200, r.text
        body = r.json()
        out.append((body["label"], body["known"], body["model_version"]))
    return out


@contextmanager
def _fresh_target(database_url: str, tmp_path: Path) -> Iterator[str]:
    if normalise_url(database_url).get_backend_name() == "sqlite":
        yield sqlite_url(tmp_path / "restored")
        return
    url = create_pg_database(pg_admin_url(), prefix="den3d_restore")
    try:
        yield url
    finally:
        drop_pg_database(url, pg_admin_url())


def _backup_while_a_teacher_stores_examples(
    live: TestClient, database_url: str, backup_file: Path
) -> None:
    """``den3d backup`` taken mid-traffic: a teacher keeps storing examples (and queueing jobs)."""
    stop = threading.Event()
    taught: list[int] = []
    failures: list[str] = []

    def teacher() -> None:
        variant = 10
        while not stop.is_set():
            r = live.post(
                "/v1/teach",
                data={"label": f"cat{variant % 3}"},
                files=multipart(synthetic_triplet(variant % 3, variant)),
                headers=TEACH,
            )
            if r.status_code != 202:
                failures.append(r.text)
                return
            taught.append(variant)
            variant += 1

    thread = threading.Thread(target=teacher)
    thread.start()
    try:
        while len(taught) < 2 and not failures:  # the backup starts mid-traffic
            stop.wait(0.01)
        assert main(["backup", str(backup_file), "--database-url", database_url]) == 0
    finally:
        stop.set()
        thread.join(timeout=60)
    assert not failures, failures
    assert not thread.is_alive()


def test_a_backup_taken_while_teaching_restores_with_every_version_and_the_same_answers(
    make_client: Callable[..., TestClient],
    database_url: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    live = make_client()
    teach_synthetic(live, 0)
    teach_synthetic(live, 1)
    run_worker(live)
    teach_synthetic(live, 2)
    run_worker(live)
    models = live.get("/v1/models", headers=READ).json()
    assert models["active_version"] == 2

    before_examples = _total_examples(live)
    before_changes = len(_changes(live))
    backup_file = tmp_path / "backups" / "den3d.backup"
    _backup_while_a_teacher_stores_examples(live, database_url, backup_file)
    after_examples = _total_examples(live)
    assert after_examples > before_examples
    magic = SQLITE_MAGIC if database_url.startswith("sqlite") else PG_DUMP_MAGIC
    assert backup_file.read_bytes().startswith(magic)
    assert not list(backup_file.parent.glob(".*partial"))
    assert '"bytes"' in capsys.readouterr().out

    with _fresh_target(database_url, tmp_path) as restored_url:
        assert main(["restore", str(backup_file), "--database-url", restored_url]) == 0
        restored = make_client(database_url=restored_url)

        assert restored.get("/v1/models", headers=READ).json() == models
        examples = _total_examples(restored)
        assert before_examples <= examples <= after_examples
        changes = _changes(restored)
        assert before_changes <= len(changes)
        # The restored changes are the live ones of the snapshot: the same rows, in order.
        live_changes = _changes(live)
        assert changes == live_changes[len(live_changes) - len(changes) :]
        assert _answers(restored) == _answers(live)
        assert [a[0] for a in _answers(restored)] == ["cat0", "cat1", "cat2"]

        # A second restore onto the now occupied database is refused, --force replaces it.
        capsys.readouterr()
        assert main(["restore", str(backup_file), "--database-url", restored_url]) == 1
        assert "already holds tables" in capsys.readouterr().err
        restored.__exit__(None, None, None)  # the service stops before its database is replaced
        assert main(["restore", str(backup_file), "--database-url", restored_url, "--force"]) == 0
        again = make_client(database_url=restored_url)
        assert again.get("/v1/models", headers=READ).json() == models
        assert _total_examples(again) == examples
        again.__exit__(None, None, None)


def test_restore_refuses_what_it_cannot_restore(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    target = sqlite_url(tmp_path / "target")
    assert main(["restore", str(tmp_path / "missing.backup"), "--database-url", target]) == 1
    assert "no backup at" in capsys.readouterr().err

    junk = tmp_path / "junk.backup"
    junk.write_bytes(b"not a backup at all")
    assert main(["restore", str(junk), "--database-url", target]) == 1
    assert "neither a SQLite database nor a pg_dump" in capsys.readouterr().err

    dump = tmp_path / "pg.backup"
    dump.write_bytes(PG_DUMP_MAGIC + b"\x01\x0e")
    assert main(["restore", str(dump), "--database-url", target]) == 1
    assert "is a postgresql backup; it cannot be restored into sqlite" in capsys.readouterr().err


def test_backup_refuses_a_database_that_is_not_den3d_s(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    missing = sqlite_url(tmp_path, "never-created.db")
    assert main(["backup", str(tmp_path / "b.backup"), "--database-url", missing]) == 1
    assert "does not exist" in capsys.readouterr().err
    assert not (tmp_path / "never-created.db").exists()
    assert not (tmp_path / "b.backup").exists()


def test_a_password_never_reaches_the_output(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    url = "postgresql+psycopg://den3d:s3cret-pw@127.0.0.1:1/den3d?connect_timeout=1"
    assert main(["backup", str(tmp_path / "b.backup"), "--database-url", url]) == 1
    captured = capsys.readouterr()
    assert "s3cret-pw" not in captured.err + captured.out
    assert "***" in captured.err
