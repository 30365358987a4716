"""The examples run with any python: the repository's root is put on ``sys.path``, and a python
without den3d's packages (the system one) re-runs them in ``.venv``."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def base_python() -> Path:
    """The interpreter the venv was made from: it has neither den3d nor (usually) numpy."""
    for name in (f"python{sys.version_info.major}.{sys.version_info.minor}", "python3"):
        candidate = Path(sys.base_prefix) / "bin" / name
        if candidate.exists():
            return candidate
    pytest.skip(f"no base interpreter under {sys.base_prefix}")


@pytest.mark.skipif(sys.prefix == sys.base_prefix, reason="tests run outside a virtualenv")
def test_make_clouds_runs_with_the_base_python_from_another_directory(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH")}
    done = subprocess.run(
        [
            str(base_python()),
            str(ROOT / "examples" / "make_clouds.py"),
            str(tmp_path / "topic"),
            "--families",
            "chair,mug",
            "--instances",
            "1",
        ],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in (tmp_path / "topic").iterdir()) == [
        "000_chair_0.npy",
        "001_mug_0.npy",
        "labels.json",
    ]
