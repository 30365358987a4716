"""A category the active version lacks after a rollback says so, and can be learned again or
forgotten (over HTTP on SQLite and PostgreSQL, the worker in-process)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest
from fastapi.testclient import TestClient

from service.cli import main
from tests.faults.processes import synthetic_triplet
from tests.service.conftest import ADMIN, READ, TEACH, b64, run_worker

ADMIN_KEY = ADMIN["Authorization"].split()[1]


def teach(client: TestClient, label: str, category: int) -> None:
    examples = [{"views": b64(synthetic_triplet(category, v))} for v in range(2)]
    r = client.post("/v1/teach", json={"label": label, "examples": examples}, headers=TEACH)
    assert r.status_code == 202, r.text
    run_worker(client)


def newest(client: TestClient) -> int:
    return max(v["version"] for v in client.get("/v1/models", headers=READ).json()["versions"])


def activate(client: TestClient, version: int) -> None:
    r = client.post(f"/v1/models/{version}/activate", headers=ADMIN)
    assert r.status_code == 200, r.text


def categories(client: TestClient) -> dict[str, dict[str, Any]]:
    listed = client.get("/v1/categories", headers=READ).json()["categories"]
    return {c["name"]: c for c in listed}


def active_categories(client: TestClient) -> list[str]:
    number = client.get("/v1/models", headers=READ).json()["active_version"]
    return sorted(client.get(f"/v1/models/{number}", headers=READ).json()["categories"])


def rolled_back(client: TestClient) -> tuple[int, int]:
    """ring and box (v1), then kitty (v2), rolled back to v1 and v2 discarded."""
    teach(client, "ring", 0)
    teach(client, "box", 1)
    first = newest(client)
    activate(client, first)
    teach(client, "kitty", 3)
    second = newest(client)
    activate(client, second)
    assert categories(client)["kitty"]["state"] == "learned"
    activate(client, first)  # the rollback
    r = client.post(f"/v1/models/{second}/discard", headers=ADMIN)
    assert r.status_code == 200, r.text
    return first, second


@pytest.fixture
def manual(make_client: Callable[..., TestClient]) -> TestClient:
    return make_client(promotion_policy="manual")  # every version waits for an admin


def test_a_category_left_out_by_a_rollback_says_so_and_can_be_learned_again(
    manual: TestClient,
) -> None:
    client = manual
    _, second = rolled_back(client)
    kitty = categories(client)["kitty"]
    assert kitty["output_index"] is None and kitty["example_count"] == 2
    assert kitty["state"] == "not_learned"
    assert f"learned by v{second}, which is not active" in kitty["note"]
    assert "POST /v1/categories/{name}/learn" in kitty["note"]
    assert categories(client)["ring"]["state"] == "learned"

    # The next version (another teach) leaves it out: it is still said to be left out.
    teach(client, "cone", 2)
    activate(client, newest(client))
    assert active_categories(client) == ["box", "cone", "ring"]
    assert categories(client)["kitty"]["state"] == "not_learned"

    r = client.post("/v1/categories/kitty/learn", headers=ADMIN)
    assert r.status_code == 202, r.text
    assert r.json()["category"] == "kitty" and r.json()["examples_queued"] == 2
    assert categories(client)["kitty"]["state"] == "pending"
    again = client.post("/v1/categories/kitty/learn", headers=ADMIN)  # joins the queued job
    assert again.status_code == 202 and again.json()["job_id"] == r.json()["job_id"]
    run_worker(client)
    activate(client, newest(client))
    assert active_categories(client) == ["box", "cone", "kitty", "ring"]
    assert categories(client)["kitty"]["state"] == "learned"
    r = client.post("/v1/categories/kitty/learn", headers=ADMIN)
    assert r.status_code == 409 and "already learned" in r.json()["detail"]
    assert client.post("/v1/categories/nothing/learn", headers=ADMIN).status_code == 404
    assert client.post("/v1/categories/kitty/learn", headers=TEACH).status_code == 403


def test_a_category_left_out_by_a_rollback_can_be_forgotten(manual: TestClient) -> None:
    client = manual
    rolled_back(client)
    r = client.delete("/v1/categories/kitty", headers=ADMIN)
    assert r.status_code == 202, r.text
    run_worker(client)
    assert "kitty" not in categories(client)
    assert active_categories(client) == ["box", "ring"]


def test_den3d_categories_shows_the_state_and_learns(
    manual: TestClient, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import service.cli.client as client_module

    client = manual

    class InProcess(client_module.Den3dClient):
        def __init__(self, url: str | None = None, api_key: str | None = None, **kw: Any) -> None:
            super().__init__(url, api_key, http=client, **kw)

    monkeypatch.setattr(client_module, "Den3dClient", InProcess)
    rolled_back(client)
    capsys.readouterr()
    assert main(["categories", "list", "--key", ADMIN_KEY]) == 0
    lines = capsys.readouterr().out.splitlines()
    kitty = lines.index(next(line for line in lines if line.startswith("kitty ")))
    assert "state=not_learned" in lines[kitty] and "den3d categories learn" in lines[kitty + 1]
    assert main(["categories", "learn", "kitty", "--key", ADMIN_KEY]) == 0
    out = capsys.readouterr().out
    assert out.startswith("'kitty': 2 examples queued to be learned into the next version")
