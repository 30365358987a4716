"""A fresh venv with only the light client installed (``pip install clients/python``).

Made once per test session (several test modules use it) and shared through pytest's base
temporary folder. The venv has no system site-packages; pip resolves httpx through the
machine's ordinary pip configuration (its local indexes and wheel folders, then PyPI).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
CLIENT_SOURCE = ROOT / "clients" / "python"
#: Bounded: the venv takes seconds; the install resolves httpx and its five small dependencies.
VENV_TIMEOUT_S = 120
INSTALL_TIMEOUT_S = 300
#: What a light client must never bring along (nor find on its path).
HEAVY = ("torch", "numpy", "pydantic", "onnxruntime", "onnx", "psycopg", "matplotlib", "service")


def light_env() -> dict[str, str]:
    """The environment for the light venv's processes: nothing pointing into the checkout."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "VIRTUAL_ENV"))}
    return {**env, "PIP_DISABLE_PIP_VERSION_CHECK": "1", "PIP_NO_INPUT": "1"}


def light_python(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The python of the session's light venv, made on first use."""
    return package_venv(tmp_path_factory, "light-client-venv", [CLIENT_SOURCE]) / "python"


def package_venv(tmp_path_factory: pytest.TempPathFactory, name: str, sources: list[Path]) -> Path:
    """The ``bin`` folder of a session venv ``name`` holding only the distributions in
    ``sources`` (and what they depend on), made on first use."""
    base = tmp_path_factory.getbasetemp() / name
    bin_dir = base / "venv" / "bin"
    done = base / "installed"
    if done.exists():
        return bin_dir
    shutil.rmtree(base, ignore_errors=True)
    base.mkdir(parents=True)
    # Copies: the in-tree builds must not write build/ or *.egg-info into the checkout.
    copies = [base / "source" / source.name for source in sources]
    for source, copy in zip(sources, copies, strict=True):
        shutil.copytree(
            source, copy, ignore=shutil.ignore_patterns("*.egg-info", "build", "__pycache__")
        )
    made = subprocess.run(
        [sys.executable, "-m", "venv", str(base / "venv")],
        capture_output=True,
        text=True,
        timeout=VENV_TIMEOUT_S,
        env=light_env(),
    )
    assert made.returncode == 0, made.stdout + made.stderr
    installed = subprocess.run(
        [str(bin_dir / "python"), "-m", "pip", "install", "--quiet", *map(str, copies)],
        capture_output=True,
        text=True,
        timeout=INSTALL_TIMEOUT_S,
        env=light_env(),
        cwd=base,
    )
    assert installed.returncode == 0, installed.stdout + installed.stderr
    done.write_text("ok\n")
    return bin_dir


def run_light(
    python: Path, args: list[str], *, cwd: Path, timeout: float = 300
) -> subprocess.CompletedProcess[str]:
    """``python -I ...`` in the light venv: isolated, so the checkout is never on its path."""
    return subprocess.run(
        [str(python), "-I", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=light_env(),
    )
