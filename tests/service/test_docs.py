"""``/docs`` works with no network: Swagger UI from this server's own assets, in real chromium.

The browser half drives Debian's chromium through playwright like ``test_ui.py`` (the
``chromium`` fixture of :mod:`tests.support.browser`: skipped with BROWSER TEST SKIPPED where
there is none, a failure under ``DEN3D_TEST_REQUIRE_BROWSER=1``), with every request that leaves
127.0.0.1 aborted and recorded, so a CDN reference fails the test instead of loading from the
internet.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx
import pytest
from fastapi.testclient import TestClient

from models.backbone import Backbone
from service.api.app import create_app
from service.settings import Settings
from tests.faults.processes import ApiProcess, serving

EXTERNAL_URL = re.compile(r"""(?:src|href|url)\s*[=:(]\s*["']?\s*(?:https?:)?//""", re.I)
HTTP_METHODS = {"get", "put", "post", "delete", "patch", "head", "options", "trace"}


@pytest.fixture
def app_client(tmp_path: Path, backbone: Backbone) -> Iterator[TestClient]:
    settings = Settings(database_url=f"sqlite:///{tmp_path / 'den3d.db'}", api_keys="")
    # Open mode answers loopback Host names only (service/security/guards.py).
    app = create_app(settings, backbone=backbone)
    with TestClient(app, base_url="http://127.0.0.1") as client:
        yield client


def test_docs_page_and_its_assets_are_served_locally(app_client: TestClient) -> None:
    r = app_client.get("/docs")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    html = r.text
    assert "http://" not in html and "https://" not in html and not EXTERNAL_URL.search(html)
    csp = r.headers["content-security-policy"]
    assert "default-src 'none'" in csp and "connect-src 'self'" in csp
    assert "script-src 'self' 'sha256-" in csp and "unsafe-inline" not in csp.split("style-src")[0]
    for asset in re.findall(r'(?:src|href)="(/docs/assets/[^"]+)"', html):
        got = app_client.get(asset)
        assert got.status_code == 200 and len(got.content) > 1000, asset
    assert len(re.findall(r'(?:src|href)="/docs/assets/', html)) == 3  # js, css, favicon
    assert app_client.get("/redoc").status_code == 404  # FastAPI's CDN page is off
    assert app_client.get("/docs/assets/../../pyproject.toml").status_code == 404
    assert "/docs" not in app_client.get("/openapi.json").json()["paths"]


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ApiProcess]:
    tmp = tmp_path_factory.mktemp("docs")
    api = ApiProcess("docs-serve", database_url=f"sqlite:///{tmp / 'den3d.db'}", log_dir=tmp)
    with serving(api):
        yield api


def test_swagger_ui_renders_every_operation_offline(
    chromium: Any,
    server: ApiProcess,
) -> None:
    spec = httpx.get(f"{server.url}/openapi.json", timeout=30).json()
    operations = [
        (method, path)
        for path, item in spec["paths"].items()
        for method in item
        if method in HTTP_METHODS
    ]
    page = chromium.new_page()
    external: list[str] = []
    problems: list[str] = []

    def only_this_server(route: Any) -> None:
        if urlsplit(route.request.url).netloc == f"127.0.0.1:{server.port}":
            route.continue_()
        else:
            external.append(route.request.url)
            route.abort()

    page.route("**/*", only_this_server)
    page.on("pageerror", lambda exc: problems.append(f"page error: {exc}"))
    page.on("console", lambda m: problems.append(m.text) if m.type == "error" else None)
    page.goto(f"{server.url}/docs")
    page.wait_for_selector(".opblock", timeout=30_000)
    shown = page.eval_on_selector_all(
        ".opblock",
        "els => els.map(e => [e.querySelector('.opblock-summary-method').innerText.toLowerCase(),"
        " e.querySelector('.opblock-summary-path').getAttribute('data-path')])",
    )
    assert sorted(map(tuple, shown)) == sorted(operations)
    assert page.inner_text(".info .title").startswith(spec["info"]["title"])
    # Opening an operation renders its details (schemas, responses) with the page's own CSS/JS.
    page.click(".opblock-summary-path[data-path='/v1/recognize']")
    page.wait_for_selector(".opblock.is-open .responses-wrapper", timeout=10_000)
    assert external == [] and problems == [], (external, problems)
    page.close()
