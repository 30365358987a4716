"""den3d's image, really built (docker/build.sh) and run on the host network, loopback only.

Skips when no Docker engine answers (``docker info``), saying so; ``DEN3D_TEST_REQUIRE_DOCKER=1``
makes that a failure (tests/docker/conftest.py). The build is docker/build.sh's, so with its
layer cache a second run rebuilds nothing.
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Iterator

import httpx
import pytest

from tests.docker.conftest import DOCKER_TEST_TIMEOUT_S, teach_two_categories
from tests.docker.conftest import docker as _docker
from tests.faults.processes import free_port, multipart, synthetic_triplet, wait_until
from tests.service.conftest import KEYS, READ

pytestmark = pytest.mark.timeout(DOCKER_TEST_TIMEOUT_S)


@pytest.fixture
def container(image: str) -> Iterator[str]:
    """``den3d serve`` in the image, on a free loopback port of the host network."""
    port = free_port()
    name = f"den3d-test-{uuid.uuid4().hex[:8]}"
    _docker(
        "run", "-d", "--rm", "--network", "host", "--name", name,
        "-e", f"DEN3D_API_KEYS={KEYS}", "-e", "DEN3D_TORCH_THREADS=1", "-e", f"DEN3D_PORT={port}",
        image, "den3d", "serve", "--host", "127.0.0.1", "--port", str(port),
    )  # fmt: skip
    url = f"http://127.0.0.1:{port}"

    def up() -> bool:
        try:
            return httpx.get(f"{url}/healthz", timeout=2).status_code == 200
        except httpx.HTTPError:
            return False

    try:
        wait_until(up, 180, f"den3d serve in {name}", every=0.5)
        yield url
    except AssertionError as exc:
        logs = _docker("logs", name, check=False).stdout[-3000:]
        raise AssertionError(f"{exc}\n{logs}") from None
    finally:
        _docker("rm", "-f", name, check=False, timeout=60)


def test_the_image_serves_teaches_and_recognizes(container: str, image: str) -> None:
    with httpx.Client(base_url=container, timeout=60) as client:
        teach_two_categories(client)
        deadline = time.monotonic() + 240
        while True:  # 409 until the first version is learned and served
            r = client.post("/v1/recognize", files=multipart(synthetic_triplet(1, 5)), headers=READ)
            if r.status_code != 409 or time.monotonic() > deadline:
                break
            time.sleep(0.5)
        assert r.status_code == 200, r.text
        assert r.json()["label"] == "cat1"
        assert client.get("/readyz").status_code == 200


def test_the_image_runs_as_a_user_with_no_build_tools(image: str) -> None:
    out = _docker(
        "run", "--rm", "--network", "none", "--entrypoint", "sh", image, "-c",
        "id -u; for t in gcc cc make pip pip3; do command -v $t || true; done; "
        "python -c 'import den3d_client, service, torch; print(torch.__version__)'",
    )  # fmt: skip
    lines = out.stdout.split()
    assert lines[0] == "10001", out.stdout
    assert lines[1:] == ["2.13.0+cpu"], f"build tools left in the image: {lines[1:-1]}"
    health = _docker("image", "inspect", "-f", "{{json .Config.Healthcheck.Test}}", image)
    assert "/readyz" in health.stdout
