"""Issue 12 under kill -9: a forget, rename or merge is wholly stored or not at all, a retry
after a kill answers the change that was made, and a worker killed while writing the version
that applies it loses nothing (SQLite and PostgreSQL, real processes)."""

from __future__ import annotations

from typing import Any

import httpx
import pytest

from models.backbone import Backbone
from service.faults import FAULTS_ENV
from tests.faults.conftest import Fleet, Seeder, db_state
from tests.faults.processes import wait_until
from tests.service.conftest import ADMIN, READ

pytestmark = [pytest.mark.faults, pytest.mark.timeout(300)]

#: op -> (method, path, json body, the categories the active version has once it is applied)
OPS: dict[str, tuple[str, str, dict[str, str] | None, list[str]]] = {
    "forget": ("DELETE", "/v1/categories/cat2", None, ["cat0", "cat1"]),
    "rename": ("PATCH", "/v1/categories/cat2", {"name": "mug"}, ["cat0", "cat1", "mug"]),
    "merge": ("POST", "/v1/categories/cat2/merge", {"into": "cat1"}, ["cat0", "cat1"]),
}


def _send(client: httpx.Client, op: str) -> httpx.Response:
    method, path, body, _ = OPS[op]
    return client.request(method, path, json=body, headers=ADMIN)


def _seed(seeder: Seeder) -> int:
    for category in range(3):
        seeder.teach(category)
    return seeder.learn()


def _snapshot(seeder: Seeder, backbone: Backbone) -> tuple[Any, ...]:
    state = db_state(seeder.sessions(), backbone.identity)
    return (state.active, len(state.versions), len(state.jobs), state.stored)


@pytest.mark.parametrize("op", sorted(OPS))
def test_kill9_inside_and_after_a_change_transaction(
    op: str, fleet: Fleet, seeder: Seeder, backbone: Backbone
) -> None:
    v1 = _seed(seeder)
    before = _snapshot(seeder, backbone)

    # Killed inside the transaction: nothing of the change is stored.
    doomed = fleet.api("api-1", env={FAULTS_ENV: "change.writing=kill"})
    with doomed.client() as client, pytest.raises(httpx.TransportError):
        _send(client, op)
    assert doomed.wait_exit(timeout=30) == -9
    assert _snapshot(seeder, backbone) == before

    # Killed after the commit, before the answer: the change is stored once, and a retry
    # answers it (replayed) instead of making it twice.
    doomed = fleet.api("api-2", env={FAULTS_ENV: "change.committed=kill"})
    with doomed.client() as client, pytest.raises(httpx.TransportError):
        _send(client, op)
    assert doomed.wait_exit(timeout=30) == -9
    api = fleet.api("api-3")
    with api.client() as client:
        changes = client.get("/v1/changes", headers=READ).json()["changes"]
        assert len(changes) == 1 and changes[0]["applied_version"] is None
        r = _send(client, op)
        assert r.status_code == 200, r.text
        assert r.json()["replayed"] is True and r.json()["change"]["id"] == changes[0]["id"]

        # A worker killed while writing the version that applies it: nothing half-written.
        worker = fleet.worker("worker-1", env={FAULTS_ENV: "worker.writing=kill"})
        assert worker.wait_exit(timeout=120) == -9
        state = db_state(seeder.sessions(), backbone.identity)
        assert state.active == v1 and len(state.versions) == before[1]
        fleet.worker("worker-2")

        def applied() -> dict[str, Any] | None:
            listed = client.get("/v1/changes", headers=READ).json()["changes"]
            return listed[0] if listed[0]["applied_version"] is not None else None

        change = wait_until(applied, 120, "the change applied by a new version")
        model = client.get(f"/v1/models/{change['applied_version']}", headers=READ).json()
        assert model["active"] and sorted(model["categories"]) == OPS[op][3]
        assert [c["id"] for c in model["changes"]] == [change["id"]]
    state = db_state(seeder.sessions(), backbone.identity)
    assert len(state.versions) == before[1] + 1  # exactly one new version
    stored = before[3]
    if op == "forget":
        assert state.stored == {"cat0": stored["cat0"], "cat1": stored["cat1"]}
    elif op == "merge":
        assert state.stored == {"cat0": stored["cat0"], "cat1": stored["cat1"] + stored["cat2"]}
    else:
        assert state.stored == {"cat0": stored["cat0"], "cat1": stored["cat1"], "mug": 3}
