"""docker/: what can be checked without a Docker engine (tests/docker/test_image.py builds and
runs the image, tests/docker/test_fleet.py the compose fleet, where one answers).

The fleet in ``docker/compose.yaml`` (every service on the host network, on its own loopback
port) must run exactly what the fault tests run as real processes against the local PostgreSQL
(``tests/faults/processes.py``: the same ``den3d`` sub-commands and arguments, the same fleet
settings), with settings the service accepts.
The Dockerfile must install the pinned CPU torch, run as a non-root user and check ``/readyz``;
docker/build.sh must send only the runtime's sources.
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path
from typing import Any

import pytest
import yaml

from service.cli import build_parser, cmd_serve, cmd_worker
from service.settings import Settings
from storage.db import normalise_url
from tests.faults.processes import FLEET_API_ENV, FLEET_ENV, WORKER_ARGS, serve_args

ROOT = Path(__file__).resolve().parents[2]
DOCKER = ROOT / "docker"
KEYS = "read:compose-read-key,teach:compose-teach-key,admin:compose-admin-key"
DEN3D_SERVICES = ("api-1", "api-2", "worker")


def interpolate(value: str, env: dict[str, str]) -> str:
    """Compose's ``${VAR}``, ``${VAR:-default}`` and ``${VAR:?message}``."""

    def one(match: re.Match[str]) -> str:
        name, op, arg = match.group(1), match.group(2), match.group(3) or ""
        if name in env and env[name] != "":
            return env[name]
        if op == ":?":
            raise AssertionError(f"compose needs {name}: {arg}")
        return arg if op == ":-" else ""

    return re.sub(r"\$\{(\w+)(:-|:\?)?([^}]*)\}", one, value)


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    data = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    assert isinstance(data, dict)
    return data


def service_env(compose: dict[str, Any], name: str) -> dict[str, str]:
    raw = compose["services"][name]["environment"]
    return {k: interpolate(str(v), {"DEN3D_API_KEYS": KEYS}) for k, v in raw.items()}


def service_command(compose: dict[str, Any], name: str) -> list[str]:
    return [interpolate(str(word), {}) for word in compose["services"][name]["command"]]


def test_the_fleet_is_postgres_two_replicas_and_a_worker(compose: dict[str, Any]) -> None:
    services = compose["services"]
    assert set(services) == {"postgres", *DEN3D_SERVICES}
    # PostgreSQL and den3d from the images docker/build.sh builds: nothing to pull or build
    assert interpolate(services["postgres"]["image"], {}) == "den3d-postgres:15"
    for name in DEN3D_SERVICES:
        assert interpolate(services[name]["image"], {}) == "den3d:latest"
        assert "build" not in services[name]
        assert services[name]["depends_on"]["postgres"]["condition"] == "service_healthy"
    assert services["worker"]["healthcheck"] == {"disable": True}
    assert "pgdata" in compose["volumes"]


def test_every_service_is_on_the_host_network_on_its_own_loopback_port(
    compose: dict[str, Any],
) -> None:
    """`dockerd --bridge=none` has no bridge: no published ports, no container addresses."""
    services = compose["services"]
    for name, service in services.items():
        assert service["network_mode"] == "host", name
        assert "ports" not in service and "networks" not in service, name
    ports = {}
    for name in ("api-1", "api-2"):
        command = service_command(compose, name)
        assert command[command.index("--host") + 1] == "127.0.0.1"
        ports[name] = int(command[command.index("--port") + 1])
        # the port the image's HEALTHCHECK probes is the one served
        assert service_env(compose, name)["DEN3D_PORT"] == str(ports[name])
    postgres = services["postgres"]
    ports["postgres"] = int(interpolate(postgres["environment"]["PGPORT"], {}))
    assert ports == {"api-1": 8001, "api-2": 8002, "postgres": 55432}
    # each configurable, so a test (or a host with those ports taken) can move them
    assert "${API_1_PORT:-8001}" in services["api-1"]["command"]
    assert "${API_2_PORT:-8002}" in services["api-2"]["command"]
    assert postgres["environment"]["PGPORT"] == "${POSTGRES_PORT:-55432}"
    assert "127.0.0.1" in postgres["healthcheck"]["test"]


def test_commands_are_the_ones_the_fault_tests_run(compose: dict[str, Any]) -> None:
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["den3d"] == "service.cli:main"  # `den3d X` == `python -m service.cli X`
    for name, port in (("api-1", 8001), ("api-2", 8002)):
        command = service_command(compose, name)
        assert command == ["den3d", *serve_args("127.0.0.1", port)]
        assert build_parser().parse_args(command[1:]).func is cmd_serve
    assert service_command(compose, "worker") == ["den3d", *WORKER_ARGS]
    assert build_parser().parse_args(WORKER_ARGS).func is cmd_worker


@pytest.mark.parametrize("name", DEN3D_SERVICES)
def test_environment_is_the_fleet_settings_and_valid(
    compose: dict[str, Any], name: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    env = service_env(compose, name)
    expected = FLEET_API_ENV if name.startswith("api") else FLEET_ENV
    assert expected.items() <= env.items()
    fields = set(Settings.model_fields)
    assert {k for k in env if k.removeprefix("DEN3D_").lower() not in fields} == set()
    # The image sets DEN3D_HOST=0.0.0.0: keys are then mandatory, and these are accepted.
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    monkeypatch.setenv("DEN3D_HOST", "0.0.0.0")
    settings = Settings()
    assert settings.keys and not settings.open_access
    url = normalise_url(settings.database_url)
    assert url.drivername == "postgresql+psycopg"  # the driver the fault tests use
    postgres = {
        k: interpolate(v, {}) for k, v in compose["services"]["postgres"]["environment"].items()
    }
    assert url.host == "127.0.0.1" and url.port == int(postgres["PGPORT"])
    assert url.database == postgres["POSTGRES_DB"] and url.username == postgres["POSTGRES_USER"]
    assert url.password == postgres["POSTGRES_PASSWORD"]
    assert settings.start_worker is (name == "worker")


def test_all_den3d_services_share_one_database(compose: dict[str, Any]) -> None:
    urls = {service_env(compose, n)["DEN3D_DATABASE_URL"] for n in DEN3D_SERVICES}
    assert len(urls) == 1


def test_postgres_image_is_debians_package_on_the_same_base_listening_on_loopback() -> None:
    dockerfile = (DOCKER / "postgres" / "Dockerfile").read_text()
    assert "FROM ${BASE_IMAGE}" in dockerfile
    assert re.search(
        r"apt-get install -y --no-install-recommends\s+\\?\s*\"postgresql-", dockerfile
    )
    assert "USER postgres" in dockerfile and "STOPSIGNAL SIGINT" in dockerfile
    entrypoint = (DOCKER / "postgres" / "entrypoint.sh").read_text()
    assert "POSTGRES_LISTEN=${POSTGRES_LISTEN:-127.0.0.1}" in entrypoint
    assert "--auth-host=scram-sha-256" in entrypoint
    assert (DOCKER / "postgres" / "entrypoint.sh").stat().st_mode & 0o111
    # docker/build.sh builds it on the base it uses for den3d, with apt-get on the host network
    script = re.sub(r"\\\n\s*", " ", (DOCKER / "build.sh").read_text())
    build = re.search(r"docker build --network host -f docker/postgres/Dockerfile [^\n]*", script)
    assert build and '--build-arg BASE_IMAGE="$BASE"' in build.group(0)
    assert build.group(0).rstrip().endswith(" docker/postgres")


def dockerfile_instructions() -> list[tuple[str, str]]:
    text = (DOCKER / "Dockerfile").read_text().replace("\\\n", " ")
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            word, _, rest = line.partition(" ")
            out.append((word.upper(), rest.strip()))
    return out


def test_dockerfile_cpu_torch_non_root_and_readyz_healthcheck() -> None:
    instructions = dockerfile_instructions()
    words = [w for w, _ in instructions]
    froms = [rest for w, rest in instructions if w == "FROM"]
    # the dependencies, den3d, the runtime: a code change rebuilds only den3d's small layers
    assert froms == ["${BASE_IMAGE} AS deps", "${BASE_IMAGE} AS app", "${BASE_IMAGE}"]
    assert instructions[0] == ("ARG", "BASE_IMAGE=python:3.11-slim")
    runtime = instructions[len(words) - words[::-1].index("FROM") - 1 :]
    body = dict(runtime)
    runs = [rest for w, rest in instructions if w == "RUN"]
    # torch first, pinned to the Makefile's version, from the local CPU wheel only
    makefile = (ROOT / "Makefile").read_text()
    pinned = re.search(r"install --quiet torch==([0-9.]+)", makefile)
    assert pinned and ("ARG", f"TORCH_VERSION={pinned.group(1)}") in instructions
    torch = [r for r in runs if "torch==" in r]
    assert "--find-links /tmp/build/wheels" in torch[0] and "pip install" in torch[0]
    assert all('"torch==${TORCH_VERSION}+cpu"' in r for r in torch)
    project = next(i for i, r in enumerate(runs) if "install --no-deps" in r)
    assert "--python /opt/den3d/bin/python" in runs[project] and runs[project].endswith(" .")
    assert runs.index(torch[0]) < project
    # den3d depends on the light client, which is not on PyPI: installed from the checkout first
    assert runs.index("pip install ./clients/python") < project
    # no pip (nor setuptools, wheel) left in the runtime's virtualenv; no compiler anywhere
    requirements = next(i for i, r in enumerate(runs) if "requirements.txt" in r)
    assert runs[requirements].endswith("pip uninstall -y -q pip setuptools wheel")
    assert requirements < project
    assert not any(re.search(r"\b(gcc|build-essential|apt-get install)\b", r) for r in runs)
    user = body["USER"].split(":")[0]
    assert user not in ("root", "0") and words.index("USER") < words.index("CMD")
    assert "/readyz" in body["HEALTHCHECK"] and "127.0.0.1:" in body["HEALTHCHECK"]
    assert yaml.safe_load(body["CMD"]) == ["den3d", *serve_args("0.0.0.0", 8000)]
    assert "8000" in body["EXPOSE"]
    assert ("COPY", "--from=deps /opt/den3d /opt/den3d") in runtime
    assert ("COPY", "--from=app /opt/den3d-app /opt/den3d-app") in runtime
    assert not any(w == "RUN" and "pip" in rest for w, rest in runtime)
    baked = [rest for w, rest in instructions if w in ("ENV", "ARG")]
    assert not any("DEN3D_API_KEYS" in rest for rest in baked), "no keys in the image"
    for package in ("clients/python/", "models/", "storage/", "service/"):
        assert any(w == "COPY" and rest.startswith(package) for w, rest in instructions)


def test_build_context_sends_only_what_the_image_needs() -> None:
    """docker/build.sh assembles the context: the runtime's sources, the wheel, the CA bundle."""
    script = (DOCKER / "build.sh").read_text()
    sources = re.search(r"tar -c [^\n]*\\\n\s*(?P<paths>[^|]+)\|", script)
    assert sources, "build.sh copies the sources with one tar"
    assert sources.group("paths").split() == [
        "pyproject.toml",
        "README.md",
        "models",
        "storage",
        "service",
        "clients/python",
    ]
    assert "--exclude=__pycache__" in script and "docker build --network host" in script
    assert (DOCKER / ".gitignore").read_text().split()[-1] == ".context/"
