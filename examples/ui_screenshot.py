"""Refresh ``docs/ui.png``: a real ``den3d serve`` taught by README's tour, shot in a browser.

Starts ``den3d serve`` on 127.0.0.1 (its own worker, no keys, a temporary SQLite database),
runs README's five-minute tour against it (its ``sh`` blocks, in order, as a reader would),
then opens ``/ui`` in headless Chromium (Debian's ``/usr/bin/chromium`` through the
``playwright`` package; never ``playwright install``) and saves a full-page screenshot::

    .venv/bin/python examples/ui_screenshot.py docs/ui.png

It exits non-zero, and writes nothing, when a tour step fails.
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
#: The README blocks' shell: stop at the first failure, and on an HTTP error status.
PRELUDE = 'set -euo pipefail\ncurl() { command curl --fail-with-body --max-time 120 "$@"; echo; }\n'
SKIP = re.compile(r"^<!-- readme-test: skip \(.+\) -->$")


def tour_blocks(readme: str) -> list[str]:
    """README's ``sh`` blocks that a reader runs (those without a skip marker), in order."""
    blocks: list[str] = []
    lines = readme.splitlines()
    for i, line in enumerate(lines):
        if line.strip() != "```sh":
            continue
        before = next((lines[j].strip() for j in range(i - 1, -1, -1) if lines[j].strip()), "")
        end = next(j for j in range(i + 1, len(lines)) if lines[j].startswith("```"))
        if not SKIP.match(before):
            blocks.append("\n".join(lines[i + 1 : end]) + "\n")
    return blocks


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_healthy(url: str, timeout_s: float = 180.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(f"{url}/healthz", timeout=1) as answer:
                if answer.status == 200:
                    return
        except OSError:
            time.sleep(0.5)
    raise SystemExit(f"den3d serve did not answer {url}/healthz within {timeout_s:.0f} s")


def shoot(url: str, out: Path, chromium: str) -> None:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, args=["--no-sandbox"])
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        page.goto(f"{url}/ui")
        page.wait_for_selector("body[data-loaded=true]", timeout=30_000)
        page.screenshot(path=str(out), full_page=True)
        browser.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="the PNG to write, e.g. docs/ui.png")
    parser.add_argument("--chromium", default="/usr/bin/chromium", help="the browser binary")
    args = parser.parse_args(argv)
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    with tempfile.TemporaryDirectory() as tmp:
        env = {k: v for k, v in os.environ.items() if not k.startswith("DEN3D_")}
        env.update(
            PATH=f"{BIN}{os.pathsep}{env.get('PATH', '')}",
            DEN3D_DATABASE_URL=f"sqlite:///{Path(tmp) / 'den3d.db'}",
            DEN3D_URL=url,
            DEN3D_START_WORKER="true",
        )
        with open(Path(tmp) / "serve.log", "w") as log:
            server = subprocess.Popen(
                [str(BIN / "den3d"), "serve", "--port", str(port)],
                cwd=tmp,
                env=env,
                stdout=log,
                stderr=subprocess.STDOUT,
            )
        try:
            wait_healthy(url)
            for block in tour_blocks((ROOT / "README.md").read_text(encoding="utf-8")):
                code = block.replace("localhost:8000", f"127.0.0.1:{port}")
                done = subprocess.run(["bash", "-c", PRELUDE + code], cwd=ROOT, env=env)
                if done.returncode != 0:
                    print(f"a tour step failed ({done.returncode}):\n{code}", file=sys.stderr)
                    return 1
            shoot(url, args.out, args.chromium)
        finally:
            server.send_signal(signal.SIGTERM)
            server.wait(60)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
