"""docker/compose.yaml really run: PostgreSQL, two API replicas and a worker, on the host network.

The fleet comes up on free loopback ports (POSTGRES_PORT, API_1_PORT, API_2_PORT) under a
project name of its own; two categories are taught through replica 1, the worker learns and
activates the first version, and replica 2 recognizes a held-out object with it. The fleet is
always taken down again, its database volume included. Skips when no Docker engine answers,
saying so; ``DEN3D_TEST_REQUIRE_DOCKER=1`` makes that a failure (tests/docker/conftest.py).
"""

from __future__ import annotations

import os
import secrets
import shutil
import subprocess
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from functools import partial

import httpx
import psycopg
import pytest

from tests.docker.conftest import (
    DOCKER_TEST_TIMEOUT_S,
    ROOT,
    docker,
    missing,
    teach_two_categories,
)
from tests.faults.processes import free_port, multipart, synthetic_triplet, wait_until
from tests.service.conftest import KEYS, READ

pytestmark = pytest.mark.timeout(DOCKER_TEST_TIMEOUT_S)

COMPOSE_FILE = ROOT / "docker" / "compose.yaml"
#: From `up` to both replicas answering /healthz (torch imported, backbone built, 2 cores).
UP_TIMEOUT_S = 240.0
#: From the last teach to a version active and served by replica 2.
LEARN_TIMEOUT_S = 240.0
#: From replica 2 serving the active version to both replicas ready (each polls on its own).
READY_TIMEOUT_S = 60.0
DOWN_TIMEOUT_S = 180.0
#: Test-only tuning, in a second compose file: one torch thread per process on a shared machine.
OVERRIDE = """\
services:
  api-1:
    environment:
      DEN3D_TORCH_THREADS: "1"
  api-2:
    environment:
      DEN3D_TORCH_THREADS: "1"
  worker:
    environment:
      DEN3D_TORCH_THREADS: "1"
"""


def compose_command() -> list[str] | None:
    """Debian's docker-compose (v1), else the `docker compose` plugin, else None."""
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    if docker("compose", "version", check=False, timeout=30).returncode == 0:
        return ["docker", "compose"]
    return None


def distinct_free_ports(n: int) -> list[int]:
    ports: set[int] = set()
    while len(ports) < n:
        ports.add(free_port())
    return sorted(ports)


@dataclass
class Fleet:
    api_1: str
    api_2: str
    postgres_port: int
    up_s: float
    compose: list[str]
    env: dict[str, str]

    def run(self, *args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [*self.compose, *args], capture_output=True, text=True, timeout=timeout, env=self.env
        )


def healthy(url: str) -> bool:
    try:
        return httpx.get(f"{url}/healthz", timeout=2).status_code == 200
    except httpx.HTTPError:
        return False


@pytest.fixture(scope="module")
def fleet(images: tuple[str, str], tmp_path_factory: pytest.TempPathFactory) -> Iterator[Fleet]:
    compose = compose_command()
    if compose is None:
        missing("no docker-compose (Debian: apt-get install docker-compose)", "no fleet was run")
        raise AssertionError  # unreachable: missing() skips or fails
    image, postgres_image = images
    pg_port, api_1_port, api_2_port = distinct_free_ports(3)
    override = tmp_path_factory.mktemp("compose") / "test.yaml"
    override.write_text(OVERRIDE)
    project = f"den3d-test-{uuid.uuid4().hex[:8]}"
    env = {
        **os.environ,
        "DEN3D_API_KEYS": KEYS,
        "DEN3D_IMAGE": image,
        "DEN3D_POSTGRES_IMAGE": postgres_image,
        "POSTGRES_PASSWORD": secrets.token_urlsafe(12),
        "POSTGRES_PORT": str(pg_port),
        "API_1_PORT": str(api_1_port),
        "API_2_PORT": str(api_2_port),
    }
    base = [*compose, "-f", str(COMPOSE_FILE), "-f", str(override), "-p", project]
    fleet = Fleet(
        api_1=f"http://127.0.0.1:{api_1_port}",
        api_2=f"http://127.0.0.1:{api_2_port}",
        postgres_port=pg_port,
        up_s=0.0,
        compose=base,
        env=env,
    )
    try:
        start = time.monotonic()
        # `up` returns once PostgreSQL is healthy and the den3d services are started.
        up = fleet.run("up", "-d", "--no-build", timeout=UP_TIMEOUT_S)
        assert up.returncode == 0, up.stdout[-3000:] + up.stderr[-3000:]
        for url in (fleet.api_1, fleet.api_2):
            wait_until(partial(healthy, url), UP_TIMEOUT_S, f"den3d serve at {url}", every=0.5)
        fleet.up_s = time.monotonic() - start
        print(f"fleet up (compose up to both replicas' /healthz): {fleet.up_s:.0f} s")
        yield fleet
    except BaseException:
        logs = fleet.run("logs", "--no-color", "--tail", "60", timeout=60)
        print(logs.stdout[-8000:])
        raise
    finally:
        down = fleet.run("down", "-v", "--remove-orphans", "-t", "30", timeout=DOWN_TIMEOUT_S)
        assert down.returncode == 0, down.stdout[-3000:] + down.stderr[-3000:]


def test_the_fleet_teaches_through_one_replica_and_recognizes_through_the_other(
    fleet: Fleet,
) -> None:
    with (
        httpx.Client(base_url=fleet.api_1, timeout=60) as api_1,
        httpx.Client(base_url=fleet.api_2, timeout=60) as api_2,
    ):
        try:
            teach_and_recognize(api_1, api_2)
        except AssertionError as exc:
            logs = fleet.run("logs", "--no-color", "--tail", "40", timeout=60).stdout
            raise AssertionError(f"{exc}\n{logs[-8000:]}") from None


def teach_and_recognize(api_1: httpx.Client, api_2: httpx.Client) -> None:
    # No model yet: the replicas are alive but not ready.
    assert api_2.get("/readyz").status_code == 503
    teach_two_categories(api_1)

    def active() -> int | None:
        r = api_1.get("/v1/models", headers=READ)
        assert r.status_code == 200, r.text
        return r.json()["active_version"]

    def learned() -> int | None:
        """The active version once the worker (a container of its own) has no job left."""
        r = api_1.get("/v1/jobs", headers=READ)
        assert r.status_code == 200, r.text
        jobs = r.json()["jobs"]
        assert not [j for j in jobs if j["status"] == "failed"], jobs
        if not jobs or any(j["status"] in ("queued", "running") for j in jobs):
            return None
        return active()

    # The teaches may be learned in one job or more; the first version may be followed by one.
    wait_until(learned, LEARN_TIMEOUT_S, "the worker's first active version", every=0.5)

    def served() -> httpx.Response | None:
        """Replica 2's answer once it serves the active version (409 before it serves any)."""
        version = active()
        r = api_2.post("/v1/recognize", files=multipart(synthetic_triplet(1, 5)), headers=READ)
        if r.status_code == 409 or (r.status_code == 200 and r.json()["model_version"] != version):
            return None
        return r

    answer = wait_until(served, LEARN_TIMEOUT_S, "replica 2 serving the active version", every=0.5)
    assert answer is not None and answer.status_code == 200, answer and answer.text
    assert answer.json()["label"] == "cat1", answer.json()
    # Each replica follows the active version on its own poll (DEN3D_VERSION_POLL_S): replica 1
    # may become ready a moment after replica 2 answered.
    for client in (api_1, api_2):
        wait_until(partial(ready, client), READY_TIMEOUT_S, f"{client.base_url} ready", every=0.2)


def ready(client: httpx.Client) -> bool:
    return client.get("/readyz").status_code == 200


def test_every_service_is_on_the_host_network_and_postgres_on_its_own_port(fleet: Fleet) -> None:
    ids = fleet.run("ps", "-q", timeout=60).stdout.split()
    assert len(ids) == 4, ids
    modes = docker("inspect", "-f", "{{.Name}} {{.HostConfig.NetworkMode}}", *ids).stdout
    assert all(line.split()[1] == "host" for line in modes.splitlines()), modes
    # PostgreSQL answers on 127.0.0.1 at the port the fleet was given, with the password given.
    url = (
        f"postgresql://den3d:{fleet.env['POSTGRES_PASSWORD']}@127.0.0.1:{fleet.postgres_port}/den3d"
    )
    with psycopg.connect(url, connect_timeout=10) as conn:
        listen = conn.execute("SHOW listen_addresses").fetchone()
        assert listen == ("127.0.0.1",)

        # the worker, a container of its own, reports to the same database
        def heartbeats() -> int:
            row = conn.execute("SELECT count(*) FROM worker_heartbeats").fetchone()
            return int(row[0]) if row else 0

        wait_until(heartbeats, 30, "a worker heartbeat")
