"""Every response carries X-Request-ID, and the id is in the log lines written for it."""

from __future__ import annotations

import logging
import re
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient
from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import PlainTextResponse
from starlette.routing import Route

from service.observability import logs
from service.observability.request_id import RequestIdMiddleware, accepted
from tests.service.conftest import READ
from tests.support.server import Server


def test_ids_are_answered_kept_when_well_formed_and_replaced_otherwise(client: TestClient) -> None:
    r = client.get("/v1/models", headers=READ)
    assert re.fullmatch(r"[0-9a-f]{32}", r.headers["x-request-id"])
    r = client.get("/v1/models", headers={**READ, "X-Request-ID": "robot-7:frame.0042"})
    assert r.headers["x-request-id"] == "robot-7:frame.0042"
    for bad in ("has space", "x" * 129, "new\\nline", "", "ünï"):
        assert accepted(bad) != bad and re.fullmatch(r"[0-9a-f]{32}", accepted(bad))
    # Errors carry it too (here the key check's 401).
    r = client.get("/v1/models", headers={"X-Request-ID": "no-key-1"})
    assert r.status_code == 401 and r.headers["x-request-id"] == "no-key-1"


def test_the_id_is_on_every_log_record_written_while_serving(
    caplog: pytest.LogCaptureFixture,
) -> None:
    logs.install()
    log = logging.getLogger("den3d.test")

    def endpoint(request: Request) -> PlainTextResponse:
        log.warning("inside the request")
        return PlainTextResponse("ok")

    app = Starlette(routes=[Route("/", endpoint)])
    app.add_middleware(RequestIdMiddleware)
    with caplog.at_level(logging.WARNING, logger="den3d.test"):
        TestClient(app).get("/", headers={"X-Request-ID": "trace-me-1"})
        log.warning("outside")
    ids = [getattr(r, "request_id", None) for r in caplog.records]
    assert ids == ["trace-me-1", "-"]
    line = logging.Formatter(logs.FORMAT).format(caplog.records[0])
    assert "[trace-me-1]" in line


def test_the_access_log_of_den3d_serve_names_the_id(tmp_path: Path) -> None:
    server = Server(tmp_path / "db.sqlite", tmp_path / "server.log")
    server.start()
    try:
        r = httpx.get(f"{server.url}/healthz", headers={"X-Request-ID": "e2e-trace-0001"})
        assert r.headers["x-request-id"] == "e2e-trace-0001"
    finally:
        server.stop()
    lines = [ln for ln in server.log.read_text().splitlines() if "e2e-trace-0001" in ln]
    assert any("/healthz" in ln for ln in lines), server.log.read_text()[-2000:]
