"""The ops dashboard (`GET /ui`) in a real headless chromium against a real `den3d serve`.

The browser test needs Debian's chromium (/usr/bin/chromium) and the playwright package; it
never downloads a browser. `.ci/run` installs chromium when it is missing and sets
DEN3D_TEST_REQUIRE_BROWSER=1, so there a missing browser fails instead of skipping. Set
DEN3D_UI_SCREENSHOT=docs/ui.png to refresh the screenshot README shows.
"""

from __future__ import annotations

import base64
import hashlib
import os
import re
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from service.cli.client import Den3dClient
from tests.conftest import coil20_triplet
from tests.support.browser import CHROMIUM, watch
from tests.support.server import ADMIN_KEY, READ_KEY, TEACH_KEY, Server

TAUGHT = {"duck": 1, "block": 2, "car": 3}


@pytest.fixture(scope="module")
def taught_server(tmp_path_factory: pytest.TempPathFactory, coil20: Path) -> Iterator[Server]:
    """A live server that learned three COIL-20 categories (so two model versions)."""
    tmp = tmp_path_factory.mktemp("ui-server")
    srv = Server(tmp / "den3d.db", tmp / "server.log")
    srv.start()
    with Den3dClient(srv.url, TEACH_KEY, wait_timeout_s=180) as client:
        for label, obj in TAUGHT.items():  # one request, so one job, per category
            examples = [coil20_triplet(coil20, obj, s) for s in (0, 4, 8, 12)]
            done = client.teach(label, examples=examples, wait=True)
            assert done.job is not None and done.job.status == "succeeded", done
    yield srv
    srv.stop()


def test_dashboard_is_one_self_contained_page_pinned_by_its_csp(client: TestClient) -> None:
    r = client.get("/ui")  # public: the page holds no data
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    html = r.text
    assert re.findall(r'(?:src|href)="([^"]*)"', html) == ["data:,"]  # nothing to fetch
    csp = r.headers["content-security-policy"]
    script = re.search(r"<script>(.*?)</script>", html, re.S)
    assert script is not None
    digest = base64.b64encode(hashlib.sha256(script.group(1).encode()).digest()).decode()
    assert f"script-src 'sha256-{digest}'" in csp and "connect-src 'self'" in csp
    assert "unsafe-inline" not in csp and "frame-ancestors 'none'" in csp
    assert client.get("/v1/models").status_code == 401  # ...but its data calls need a key


def _the_tables_show_what_the_api_says(page: Any, api: Den3dClient, models: Any) -> None:
    """The active version, the versions table and chart, the categories and jobs, as the API."""
    assert page.inner_text("#active-version") == "v2"
    rows = page.locator("#versions tbody tr")
    assert rows.count() == 2
    for v in models.versions:
        cells = page.locator(f'#versions tr[data-version="{v.version}"] td').all_inner_texts()
        assert cells[1] == ("–" if v.parent_version is None else f"v{v.parent_version}")
        assert cells[2] == f"{len(v.categories)}: {', '.join(v.categories)}"
        assert cells[3].endswith(f"= {sum(v.hidden_sizes)}")
        assert cells[4].replace(",", "") == str(v.params)
        assert v.validation_accuracy is not None
        assert cells[5] == f"{100 * v.validation_accuracy:.1f} %"
    assert page.locator("svg#chart rect[data-version]").count() == 2
    dots = page.locator("svg#chart circle[data-version]")
    assert dots.count() == 2 and dots.first.get_attribute("data-accuracy") is not None

    cats = {c.name: c.example_count for c in api.categories()}
    shown = {
        row.get_attribute("data-category"): row.locator("td").nth(1).inner_text()
        for row in page.locator("#categories tbody tr").all()
    }
    assert shown == {name: str(n) for name, n in cats.items()} == {k: "4" for k in TAUGHT}
    jobs = api.jobs(limit=20)
    assert page.locator("#jobs tbody tr").count() == len(jobs)
    first_done = page.locator(f'#jobs tr[data-job="{jobs[0].id}"] td').all_inner_texts()
    assert first_done[1] == "succeeded" and re.fullmatch(r"\d+\.\d s", first_done[3])


def test_dashboard_shows_the_real_versions_and_activates_one(
    chromium: Any, taught_server: Server, tmp_path: Path, coil20: Path
) -> None:
    from playwright.sync_api import expect

    api = Den3dClient(taught_server.url, ADMIN_KEY)
    models = api.models()
    assert [v.version for v in models.versions] == [2, 1] and models.active_version == 2

    page = chromium.new_page(viewport={"width": 1280, "height": 900})
    problems = watch(page)
    page.set_default_timeout(20_000)
    page.goto(f"{taught_server.url}/ui")

    # Keys are configured: without one the page says what to do instead of showing nothing.
    page.wait_for_selector("#status.error")
    assert "needs an API key" in page.inner_text("#status")

    page.fill("#key", READ_KEY)
    page.click("#save-key")
    page.wait_for_selector("body[data-loaded=true]")
    _the_tables_show_what_the_api_says(page, api, models)
    assert page.evaluate("sessionStorage.getItem('den3d.key')") == READ_KEY
    assert page.evaluate("localStorage.length") == 0

    # A new category taught while the page is open appears on its own (auto refresh).
    with Den3dClient(taught_server.url, TEACH_KEY, wait_timeout_s=180) as teacher:
        done = teacher.teach(
            "cat", examples=[coil20_triplet(coil20, 4, s) for s in (0, 6)], wait=True
        )
    assert done.job is not None and done.job.result_version == 3
    page.wait_for_selector('#versions tr[data-version="3"]', timeout=30_000)
    # (expect() polls from the driver: the page's CSP rightly refuses wait_for_function's eval)
    expect(page.locator("#active-version")).to_have_text("v3", timeout=30_000)
    shot = Path(os.environ.get("DEN3D_UI_SCREENSHOT") or tmp_path / "ui.png")
    page.screenshot(path=str(shot), full_page=True)

    # A read key may not activate: the page shows the server's reason, nothing changes.
    page.click('button[data-activate="1"]')
    expect(page.locator("#status")).to_contain_text("needs the 'admin' role")
    assert api.models().active_version == 3

    page.fill("#key", ADMIN_KEY)
    page.click("#save-key")
    page.wait_for_selector('button[data-activate="1"]:not([disabled])')
    page.click('button[data-activate="1"]')
    page.wait_for_selector("#status.info")
    assert page.inner_text("#status") == "v1 is now the active version"
    assert api.models().active_version == 1  # verified through the API, not the page
    expect(page.locator("#active-version")).to_have_text("v1")
    assert "(active)" in page.inner_text('#versions tr[data-version="1"]')
    assert page.locator('button[data-activate="1"]').is_disabled()
    assert not problems, problems
    page.close()
    api.close()


def test_chromium_is_where_ci_puts_it() -> None:
    if os.environ.get("DEN3D_TEST_REQUIRE_BROWSER") != "1" and not CHROMIUM.exists():
        pytest.skip(f"BROWSER TEST SKIPPED: {CHROMIUM} is missing (.ci/run installs it)")
    assert CHROMIUM.exists() and shutil.which(str(CHROMIUM)) is not None


def test_dashboard_warns_when_jobs_queue_with_no_live_worker(
    chromium: Any, tmp_path: Path, coil20: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from playwright.sync_api import expect

    # A fleet API replica whose workers are all gone: teaches are stored and queue up.
    monkeypatch.setenv("DEN3D_START_WORKER", "false")
    monkeypatch.setenv("DEN3D_LEARNING_REFRESH_S", "0.5")
    srv = Server(tmp_path / "den3d.db", tmp_path / "server.log")
    srv.start()
    try:
        with Den3dClient(srv.url, TEACH_KEY) as teacher:
            teacher.teach("duck", examples=[coil20_triplet(coil20, 1, 0)])
        page = chromium.new_page()
        problems: list[str] = []
        page.on("pageerror", lambda exc: problems.append(f"page error: {exc}"))
        page.on(
            "console",
            lambda m: (
                problems.append(m.text)
                if m.type == "error" and "Failed to load resource" not in m.text
                else None
            ),
        )
        page.goto(f"{srv.url}/ui")  # /readyz is public: the warning needs no key
        warning = page.locator("#learning-warning")
        expect(warning).to_be_visible(timeout=20_000)
        expect(warning).to_contain_text("Learning stalled: no learning worker alive; 1 job(s)")
        assert not problems, problems
        page.close()
    finally:
        srv.stop()
