"""schemathesis against ``openapi.yaml`` on a real ``den3d serve``: no 5xx, answers match it.

Every operation gets ``DEN3D_FUZZ_EXAMPLES`` generated requests (default 12: a bounded run
inside ``make test``, derandomised so it is repeatable). The server is a real process on
loopback with a learned head and an admin key, so the handlers behind auth are reached and
well-formed views get real answers. The long run (docs/operations.md, "Fuzzing")::

    DEN3D_FUZZ_EXAMPLES=300 DEN3D_FUZZ_SEED=random .venv/bin/pytest -q tests/faults/test_fuzz_api.py

Checks: ``not_a_server_error`` (no 5xx), ``status_code_conformance`` (only documented codes),
``content_type_conformance``, ``response_headers_conformance`` and
``response_schema_conformance`` (bodies match the documented models), plus
``negative_data_rejection`` (requests that violate the schema are refused with a 4xx).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest
import schemathesis
import yaml
from hypothesis import HealthCheck, settings
from schemathesis.checks import (
    content_type_conformance,
    negative_data_rejection,
    not_a_server_error,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from models.backbone import Backbone
from tests.faults.conftest import Seeder
from tests.faults.processes import ApiProcess
from tests.service.conftest import ADMIN
from tests.support.db import sqlite_url

pytestmark = [pytest.mark.faults, pytest.mark.timeout(400)]

OPENAPI = Path(__file__).resolve().parents[2] / "openapi.yaml"
EXAMPLES = int(os.environ.get("DEN3D_FUZZ_EXAMPLES", "12"))
RANDOM = os.environ.get("DEN3D_FUZZ_SEED", "") == "random"
CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
    negative_data_rejection,
]


def _without_security(document: dict) -> dict:  # type: ignore[type-arg]
    """The contract minus its Bearer declarations: every call carries the admin key, and
    schemathesis would otherwise count "key header removed, then re-added by us" as accepted
    negative data. Authentication itself is tested by tests/security."""
    for operations in document.get("paths", {}).values():
        for operation in operations.values():
            operation.pop("security", None)
    return document


schema = schemathesis.openapi.from_dict(
    _without_security(yaml.safe_load(OPENAPI.read_text(encoding="utf-8")))
)


@pytest.fixture(scope="module")
def fuzz_server(tmp_path_factory: pytest.TempPathFactory, backbone: Backbone) -> Iterator[str]:
    """A real API replica on SQLite with two categories learned; its base URL."""
    directory = tmp_path_factory.mktemp("fuzz")
    url = sqlite_url(directory)
    seeder = Seeder(url, backbone)
    try:
        seeder.teach(0)
        seeder.teach(1)
        seeder.learn()
    finally:
        seeder.close()
    api = ApiProcess("fuzz-api", database_url=url, log_dir=directory)
    api.start()
    try:
        yield api.url
    finally:
        api.cleanup()
        if not_a_server_error_seen(api.log()):
            print(api.tail(8000))


def not_a_server_error_seen(log: str) -> bool:
    return "Traceback" in log or '" 500 ' in log


@schema.parametrize()
@settings(
    max_examples=EXAMPLES,
    deadline=None,
    derandomize=not RANDOM,
    database=None,
    suppress_health_check=list(HealthCheck),
)
def test_api_contract_holds_for_generated_requests(
    case: schemathesis.Case, fuzz_server: str
) -> None:
    case.call_and_validate(base_url=fuzz_server, headers=ADMIN, checks=CHECKS, timeout=60)
