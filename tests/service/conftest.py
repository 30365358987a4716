"""Service fixtures: an isolated app per test on SQLite and on PostgreSQL."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from models.backbone import Backbone
from service.api.app import create_app
from service.api.state import app_state
from service.cli.client import json_examples, multipart_views
from service.learning.worker import LearningWorker
from service.observability.tracing import OFF, Tracing
from service.runtime.core import Den3dService
from service.settings import Settings
from tests.support.browser import chromium  # noqa: F401  (module-scoped, for the page tests)
from tests.support.db import (
    BACKENDS,
    pg_admin_url,
    pg_required,
    pg_unavailable_reason,
    temporary_database_url,
)

KEYS = "read:read-key-0000-0001,teach:teach-key-0000-0001,admin:admin-key-0000-0001"
READ = {"Authorization": "Bearer read-key-0000-0001"}
TEACH = {"Authorization": "Bearer teach-key-0000-0001"}
ADMIN = {"Authorization": "Bearer admin-key-0000-0001"}


@pytest.fixture(params=BACKENDS)
def database_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    if request.param == "postgresql":
        reason = pg_unavailable_reason(pg_admin_url())
        if reason is not None:
            if pg_required():
                pytest.fail(reason)
            pytest.skip(reason)
    with temporary_database_url(request.param, tmp_path) as url:
        yield url


@pytest.fixture
def make_client(database_url: str, backbone: Backbone) -> Iterator[Callable[..., TestClient]]:
    clients: list[TestClient] = []

    def make(**overrides: Any) -> TestClient:
        values: dict[str, Any] = {"database_url": database_url, "api_keys": KEYS}
        values.update(overrides)
        app = create_app(Settings(**values), backbone=backbone)
        # A loopback Host: open mode (no keys) answers only requests addressed to localhost.
        client = TestClient(app, base_url="http://localhost")
        client.__enter__()
        clients.append(client)
        return client

    yield make
    for c in clients:
        c.__exit__(None, None, None)


@pytest.fixture
def client(make_client: Callable[..., TestClient]) -> TestClient:
    return make_client()


def service_of(client: TestClient) -> Den3dService:
    app: FastAPI = client.app  # type: ignore[assignment]
    svc: Den3dService = app_state(app).live.service
    return svc


def make_worker(
    client: TestClient, worker_id: str = "test-worker", *, tracing: Tracing = OFF
) -> LearningWorker:
    """An in-process learning worker on the app's settings, database and backbone."""
    svc = service_of(client)
    return LearningWorker(
        svc.settings,
        svc.sessions,
        feature_identity=svc.backbone.identity,
        feature_dim=svc.backbone.feature_dim,
        worker_id=worker_id,
        tracing=tracing,
    )


def run_worker(client: TestClient, *, refresh: bool = True, tracing: Tracing = OFF) -> int:
    """Run queued jobs in-process until none is left; refresh the app's head. Returns jobs run."""
    svc = service_of(client)
    worker = make_worker(client, tracing=tracing)
    n = 0
    while worker.run_once():
        n += 1
    if refresh:
        svc.registry.refresh()
        # /metrics and /readyz read the learning side from a cache refreshed every few seconds.
        app_state(client.app).live.learning_monitor.refresh()  # type: ignore[arg-type]
    return n


def b64(views: list[bytes]) -> list[str]:
    """A triplet's base64 views (a JSON body's ``views``), encoded by the client."""
    return json_examples([views])[0]["views"]


def multipart(views: list[bytes]) -> dict[str, tuple[str, bytes, str]]:
    """A triplet as multipart ``view_0..2``: the client's encoder, the one the benches use."""
    return multipart_views(views)


def teach_synthetic(client: TestClient, category: int) -> None:
    """Teach ``cat<category>`` one synthetic triplet (no dataset needed); asserts the 202."""
    from tests.faults.processes import synthetic_triplet

    r = client.post(
        "/v1/teach",
        data={"label": f"cat{category}"},
        files=multipart(synthetic_triplet(category)),
        headers=TEACH,
    )
    assert r.status_code == 202, r.text
