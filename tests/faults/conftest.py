"""Fault-test fixtures: real den3d processes on SQLite and PostgreSQL, cleaned up after each test.

``database_url`` is the service tests' fixture (a fresh database per test, both engines,
PostgreSQL skipped loudly when unreachable, failed under ``DEN3D_TEST_REQUIRE_PG=1``).
Known-good state (categories taught, versions learned) is prepared in this process with the
session backbone, so the processes under test start from it without paying for it.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker

from models.backbone import Backbone
from service.api.app import create_app
from service.settings import Settings
from storage import example_repository, job_repository, model_repository
from storage.db import make_engine, make_session_factory
from tests.faults.processes import (
    ApiProcess,
    Den3dProcess,
    WorkerProcess,
    synthetic_triplet,
)
from tests.service.conftest import KEYS, TEACH, b64, database_url, run_worker, service_of

__all__ = ["database_url"]  # re-exported fixture


class Fleet:
    """Starts API and worker processes for one test and kills whatever is left at the end."""

    def __init__(self, database_url: str, log_dir: Path) -> None:
        self.database_url = database_url
        self.log_dir = log_dir
        self.processes: list[Den3dProcess] = []

    def api(
        self,
        name: str = "api",
        *,
        env: dict[str, str] | None = None,
        database_url: str | None = None,
        start: bool = True,
    ) -> ApiProcess:
        proc = ApiProcess(
            name, database_url=database_url or self.database_url, log_dir=self.log_dir, env=env
        )
        self.processes.append(proc)
        return proc.start() if start else proc

    def worker(
        self,
        name: str = "worker",
        *,
        env: dict[str, str] | None = None,
        database_url: str | None = None,
    ) -> WorkerProcess:
        proc = WorkerProcess(
            name, database_url=database_url or self.database_url, log_dir=self.log_dir, env=env
        )
        self.processes.append(proc)
        return proc.start()

    def workers(self, n: int, *, env: dict[str, str] | None = None) -> list[WorkerProcess]:
        """``n`` workers started together (their start-ups overlap)."""
        procs = [
            WorkerProcess(
                f"worker-{i}", database_url=self.database_url, log_dir=self.log_dir, env=env
            )
            for i in range(n)
        ]
        self.processes.extend(procs)
        for proc in procs:
            Den3dProcess.start(proc)
        for proc in procs:
            proc.wait_log(" started")
        return procs

    def logs(self) -> str:
        return "\n".join(p.tail() for p in self.processes)

    def cleanup(self) -> None:
        for proc in self.processes:
            proc.cleanup()


@pytest.fixture
def fleet(database_url: str, tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[Fleet]:
    f = Fleet(database_url, tmp_path)
    yield f
    f.cleanup()
    report = getattr(request.node, "rep_call", None)
    if report is not None and report.failed:
        print(f.logs())  # shown with the failure


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[Any]) -> Iterator[None]:
    outcome = yield
    report = outcome.get_result()  # type: ignore[attr-defined]
    setattr(item, f"rep_{report.when}", report)


class Seeder:
    """Teaches and learns in this process, through the real app (in-process TestClient)."""

    def __init__(self, database_url: str, backbone: Backbone) -> None:
        self.database_url = database_url
        self.backbone = backbone
        self._client: TestClient | None = None
        self._engine: Engine | None = None

    @property
    def client(self) -> TestClient:
        if self._client is None:
            settings = Settings(database_url=self.database_url, api_keys=KEYS)
            self._client = TestClient(create_app(settings, backbone=self.backbone))
            self._client.__enter__()
        return self._client

    def teach(self, category: int, variants: Sequence[int] = (0, 1, 2)) -> str:
        """Teach synthetic category ``cat<category>`` in one request; the job id."""
        body = {
            "label": f"cat{category}",
            "examples": [{"views": b64(synthetic_triplet(category, v))} for v in variants],
        }
        r = self.client.post("/v1/teach", json=body, headers=TEACH)
        assert r.status_code == 202, r.text
        return str(r.json()["job_id"])

    def learn(self) -> int:
        """Run every queued job in this process; the active version afterwards."""
        run_worker(self.client)
        loaded = service_of(self.client).registry.current
        assert loaded is not None
        return int(loaded.version)

    def sessions(self) -> sessionmaker[Session]:
        """Read-only sessions (on SQLite they never wait for a writer's lock)."""
        if self._engine is None:
            self._engine = make_engine(self.database_url)
        return make_session_factory(self._engine, read_only=True)

    def close(self) -> None:
        if self._client is not None:
            self._client.__exit__(None, None, None)
        if self._engine is not None:
            self._engine.dispose()


@pytest.fixture
def seeder(database_url: str, backbone: Backbone) -> Iterator[Seeder]:
    s = Seeder(database_url, backbone)
    yield s
    s.close()


@dataclass
class DbState:
    """What the fault tests assert on, read in one go."""

    active: int | None
    versions: list[Any]  # ModelVersion rows without heads, oldest first
    jobs: list[Any]  # Job rows, oldest first
    stored: dict[str, int]  # examples per category
    learned: dict[str, int]  # of those, learned by some version

    def job(self, job_id: str) -> Any:
        return next(j for j in self.jobs if j.id == job_id)

    @property
    def pending(self) -> int:
        return sum(self.stored.values()) - sum(self.learned.values())


def db_state(sessions: sessionmaker[Session], identity: str) -> DbState:
    """One consistent snapshot of the database, even while workers commit.

    PostgreSQL's default READ COMMITTED gives every statement its own snapshot: a worker
    committing between two of these reads once showed a succeeded job without its version.
    REPEATABLE READ takes one snapshot for the whole transaction; SQLite's read transaction
    already keeps one snapshot from its first read.
    """
    with sessions() as s:
        if s.get_bind().dialect.name == "postgresql":
            s.connection(execution_options={"isolation_level": "REPEATABLE READ"})
        active = model_repository.get_active(s)
        return DbState(
            active=active.version if active else None,
            versions=model_repository.list_versions(s, limit=1000)[::-1],
            jobs=job_repository.list_jobs(s, limit=1000)[::-1],
            stored=example_repository.counts_by_category(s, identity),
            learned=example_repository.counts_by_category(s, identity, learned_only=True),
        )


def head_blob(sessions: sessionmaker[Session], version: int) -> bytes:
    with sessions() as s:
        return bytes(model_repository.get_version(s, version).head)
