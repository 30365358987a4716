"""Every command block README.md and the pages of ``docs/`` tell a user to run is run, against
a real ``den3d serve``.

The ```` ```sh ```` and ```` ```python ```` blocks run in order, README first and then the
pages of ``docs/`` by name (each page in its own order, as a reader follows it), in the
repository root, with ``.venv/bin`` first on ``PATH`` (the README's "activated venv"),
against one ``den3d serve`` with its own worker, no keys (open on loopback, as ``make serve``)
and a fresh SQLite database; ``localhost:8000`` / ``127.0.0.1:8000`` become its port. A block
preceded by ``<!-- readme-test: skip (why) -->`` is not run; the reason must be given. In
shell blocks ``set -euo pipefail`` holds and ``curl`` fails on an HTTP error status, so a
step that "works" with a 4xx answer fails here.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.faults.processes import ApiProcess, serving

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"
#: README, then every page of docs/ (not the generated reports in its folders).
PAGES = [README, *sorted((ROOT / "docs").glob("*.md"))]
VENV_BIN = Path(sys.executable).parent
RUN_LANGUAGES = ("sh", "python")
SKIP_MARKER = re.compile(r"^<!-- readme-test: skip \((?P<why>[^)]+)\) -->$")
#: Bounded per block: the slowest (the robot bridge, waiting for each job) takes ~30 s.
BLOCK_TIMEOUT_S = 300

#: Prepended to every shell block: fail on the first failing command, and on HTTP errors.
SHELL_PRELUDE = """set -euo pipefail
curl() { command curl --fail-with-body --max-time 120 "$@"; echo; }
"""


@dataclass(frozen=True)
class Block:
    page: str  # the file, relative to the repository root
    line: int  # of the opening fence, 1-based
    language: str
    code: str
    skip: str | None  # the marker's reason, or None: the block runs

    @property
    def name(self) -> str:
        return f"{self.page}:{self.line}:{self.language}"


def readme_blocks(text: str, page: str = "README.md") -> list[Block]:
    """The fenced blocks of ``text`` with their language and skip marker."""
    blocks: list[Block] = []
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        fence = re.match(r"^```(\w*)\s*$", lines[i])
        if not fence:
            i += 1
            continue
        start = i
        end = next(j for j in range(i + 1, len(lines)) if lines[j].startswith("```"))
        before = next((lines[j].strip() for j in range(start - 1, -1, -1) if lines[j].strip()), "")
        marker = SKIP_MARKER.match(before)
        blocks.append(
            Block(
                page,
                start + 1,
                fence.group(1),
                "\n".join(lines[start + 1 : end]) + "\n",
                marker.group("why").strip() if marker else None,
            )
        )
        i = end + 1
    return blocks


BLOCKS = [
    block
    for page in PAGES
    for block in readme_blocks(page.read_text(encoding="utf-8"), str(page.relative_to(ROOT)))
]
RUNNABLE = [b for b in BLOCKS if b.language in RUN_LANGUAGES and b.skip is None]


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_command_block_runs_or_says_why_not(page: Path) -> None:
    name = str(page.relative_to(ROOT))
    text = page.read_text(encoding="utf-8")
    markers = [n for n, line in enumerate(text.splitlines(), 1) if SKIP_MARKER.match(line)]
    blocks = [b for b in BLOCKS if b.page == name]
    skipped = [b for b in blocks if b.skip is not None]
    # Every marker sits right before a block (none left dangling after an edit), and only
    # command blocks are marked (output blocks never run anyway).
    assert len(markers) == len(skipped)
    assert all(b.language in RUN_LANGUAGES and b.skip for b in skipped)
    # Besides commands: output ("text", "json") and diagrams ("mermaid", drawn by the Markdown
    # viewer).
    shown = (*RUN_LANGUAGES, "text", "json", "mermaid")
    assert all(b.language in shown for b in blocks), [
        b.name for b in blocks if b.language not in shown
    ]


def test_the_readme_tour_runs() -> None:
    readme = [b for b in RUNNABLE if b.page == "README.md"]
    assert len(readme) >= 5, [b.name for b in readme]
    assert len(RUNNABLE) >= 10, [b.name for b in RUNNABLE]


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ApiProcess]:
    """``make serve`` as a user gets it: own worker, no keys, a fresh SQLite database."""
    tmp = tmp_path_factory.mktemp("readme")
    api = ApiProcess(
        "readme-serve",
        database_url=f"sqlite:///{tmp / 'den3d.db'}",
        log_dir=tmp,
        env={"DEN3D_START_WORKER": "true", "DEN3D_API_KEYS": ""},
    )
    with serving(api):
        yield api


def block_env(server: ApiProcess) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("DEN3D_")}
    env.update(
        PATH=f"{VENV_BIN}{os.pathsep}{env.get('PATH', '')}",
        VIRTUAL_ENV=str(VENV_BIN.parent),
        DEN3D_URL=server.url,
        DEN3D_DATABASE_URL=server.env["DEN3D_DATABASE_URL"],
        DEN3D_TORCH_THREADS="1",
    )
    env.pop("PYTHONHOME", None)
    return env


@pytest.mark.dataset("coil-20")
@pytest.mark.timeout(BLOCK_TIMEOUT_S * 2)
@pytest.mark.parametrize("block", RUNNABLE, ids=lambda b: b.name)
def test_readme_block(block: Block, server: ApiProcess) -> None:
    code = re.sub(r"(localhost|127\.0\.0\.1):8000", f"127.0.0.1:{server.port}", block.code)
    assert ":8000" not in code, f"{block.name} names port 8000 in a form this test misses"
    if block.language == "sh":
        cmd = ["bash", "-c", SHELL_PRELUDE + code]
    else:
        cmd = [str(VENV_BIN / "python"), "-c", code]
    top_level = sorted(p.name for p in ROOT.iterdir())
    done = subprocess.run(
        cmd,
        cwd=ROOT,
        env=block_env(server),
        capture_output=True,
        text=True,
        timeout=BLOCK_TIMEOUT_S,
    )
    assert done.returncode == 0, (
        f"{block.name} failed ({done.returncode}):\n{code}\n--- stdout ---\n{done.stdout[-3000:]}"
        f"\n--- stderr ---\n{done.stderr[-3000:]}\n{server.tail(3000)}"
    )
    left = sorted(set(p.name for p in ROOT.iterdir()) - set(top_level))
    assert left == [], f"{block.name} left {left} in the repository root"
