"""What the Docker tests share: the engine check and the images docker/build.sh builds.

Without a Docker engine (``docker info``) the tests that need one skip, saying so;
``DEN3D_TEST_REQUIRE_DOCKER=1`` (CI: .ci/run) makes that a failure. docker/build.sh runs once per
session and builds both images (den3d and the fleet's PostgreSQL); with its layer cache a second
run rebuilds nothing.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import httpx
import pytest

from tests.faults.processes import multipart, synthetic_triplet
from tests.service.conftest import TEACH

ROOT = Path(__file__).resolve().parents[2]
IMAGE = os.environ.get("DEN3D_IMAGE", "den3d:latest")
POSTGRES_IMAGE = os.environ.get("DEN3D_POSTGRES_IMAGE", "den3d-postgres:15")
REQUIRE_DOCKER_ENV = "DEN3D_TEST_REQUIRE_DOCKER"
BUILD_TIMEOUT_S = 1800
#: pytest-timeout's limit for a test that builds (the first one builds the images, from a fresh
#: debootstrap base in CI) and then runs containers: over the suite's 600 s default.
DOCKER_TEST_TIMEOUT_S = BUILD_TIMEOUT_S + 900


def docker(
    *args: str, timeout: float = 120, check: bool = True
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        ["docker", *args], capture_output=True, text=True, timeout=timeout, check=check
    )


def docker_required() -> bool:
    return os.environ.get(REQUIRE_DOCKER_ENV, "").strip().lower() in ("1", "true", "yes")


def missing(reason: str, what: str) -> None:
    """Skip (or, under DEN3D_TEST_REQUIRE_DOCKER=1, fail) because ``reason``."""
    reason = f"DOCKER MISSING: {reason}; {what}"
    if docker_required():
        pytest.fail(reason)
    pytest.skip(reason)


@pytest.fixture(scope="session")
def images() -> tuple[str, str]:
    """(den3d's image, the fleet's PostgreSQL image), built by docker/build.sh."""
    what = "the images were NOT built or run"
    if shutil.which("docker") is None:
        missing("no docker command (Debian: apt-get install docker.io)", what)
    elif docker("info", check=False, timeout=30).returncode != 0:
        missing("no Docker engine answers (docker/build.sh starts: dockerd --bridge=none)", what)
    built = subprocess.run(
        ["bash", "docker/build.sh"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=BUILD_TIMEOUT_S,
        env={**os.environ, "DEN3D_IMAGE": IMAGE, "DEN3D_POSTGRES_IMAGE": POSTGRES_IMAGE},
    )
    assert built.returncode == 0, built.stdout[-3000:] + built.stderr[-3000:]
    return IMAGE, POSTGRES_IMAGE


@pytest.fixture(scope="session")
def image(images: tuple[str, str]) -> str:
    return images[0]


def teach_two_categories(client: httpx.Client) -> None:
    """Three synthetic triplets each of ``cat0`` and ``cat1`` (enough for a first version)."""
    for category in (0, 1):
        for variant in range(3):
            r = client.post(
                "/v1/teach",
                data={"label": f"cat{category}"},
                files=multipart(synthetic_triplet(category, variant)),
                headers=TEACH,
            )
            assert r.status_code == 202, r.text
