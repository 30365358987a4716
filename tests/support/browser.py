"""Debian's headless chromium (/usr/bin/chromium) through playwright; never a downloaded browser.

:func:`chromium` is a module-scoped fixture (one browser per test module): it skips when the
browser or the playwright package is missing, and fails instead under
DEN3D_TEST_REQUIRE_BROWSER=1 (``.ci/run`` installs chromium and sets it). tests/service/conftest.py
registers it for the service tests. :func:`watch` collects a page's errors for the test to assert
empty.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


def browser_unavailable() -> str | None:
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "the playwright package is not installed (pip install -e '.[dev]')"
    if not CHROMIUM.exists():
        return f"{CHROMIUM} is missing (apt-get install chromium; .ci/run does this)"
    return None


@pytest.fixture(scope="module")
def chromium() -> Iterator[Any]:
    reason = browser_unavailable()
    if reason is not None:
        if os.environ.get("DEN3D_TEST_REQUIRE_BROWSER") == "1":
            pytest.fail(f"browser test required but {reason}")
        pytest.skip(f"BROWSER TEST SKIPPED: {reason}")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(
            executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS, timeout=60_000
        )
        yield browser
        browser.close()


def watch(page: Any) -> list[str]:
    """The page's errors and console errors from now on (failed loads aside): assert it empty."""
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
    return problems
