"""The gate through the real teach -> worker -> version path, on SQLite and PostgreSQL, with
real COIL-20 photographs: small mislabelled teaches are held before any held-out row exists,
new objects go live, and a decision's reason agrees with it."""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

from fastapi.testclient import TestClient

from tests.conftest import coil20_triplet
from tests.service.conftest import ADMIN, READ, TEACH, b64, run_worker

BASE = {"duck": 1, "car": 3, "cat": 4}


def teach(client: TestClient, label: str, triplets: list[list[bytes]]) -> None:
    body = {"label": label, "examples": [{"views": b64(views)} for views in triplets]}
    r = client.post("/v1/teach", json=body, headers=TEACH)
    assert r.status_code == 202, r.text


def version(client: TestClient, v: int) -> dict[str, Any]:
    r = client.get(f"/v1/models/{v}", headers=READ)
    assert r.status_code == 200, r.text
    return dict(r.json())


def active_version(client: TestClient) -> int:
    return int(client.get("/v1/models", headers=READ).json()["active_version"])


def base_world(client: TestClient, coil20: Path) -> int:
    """duck, car and cat taught 10 triplets each (two of each held out); the version learned."""
    for label, obj in BASE.items():
        teach(client, label, [coil20_triplet(coil20, obj, s) for s in range(0, 20, 2)])
    run_worker(client)
    return active_version(client)


def test_eight_duck_triplets_taught_as_toy_are_held_and_say_what_to_do(
    make_client: Callable[..., TestClient], coil20: Path
) -> None:
    client = make_client()
    v1 = base_world(client, coil20)
    # Views of the duck the active version never saw (odd starts), under a new name.
    teach(client, "toy", [coil20_triplet(coil20, 1, s) for s in range(1, 17, 2)])
    run_worker(client)
    held = version(client, v1 + 1)
    assert held["decision"] == "held", held["decision_reason"]
    assert active_version(client) == v1
    reason = held["decision_reason"]
    assert reason.startswith("held: these 8 views taught as the new category 'toy' look like")
    seen = re.search(r"'duck' to the active version \((\d)/8", reason)
    assert seen is not None and int(seen.group(1)) > 4, reason
    assert "Forget 'toy' and teach them under 'duck', or activate this version" in reason
    (entry,) = held["evaluation"]["look_alikes"]
    assert entry["looks_like"] == "duck" and entry["of"] == 8 and entry["held"]
    # Following the reason: forget "toy" and teach the views under "duck": it goes live.
    assert client.delete("/v1/categories/toy", headers=ADMIN).status_code in (200, 202)
    run_worker(client)
    teach(client, "duck", [coil20_triplet(coil20, 1, s) for s in range(1, 7, 2)])
    run_worker(client)
    after = version(client, active_version(client))
    assert after["decision"] == "promoted", after["decision_reason"]
    assert "toy" not in after["categories"] and after["version"] > v1 + 1


def test_one_mislabelled_triplet_is_held_too(
    make_client: Callable[..., TestClient], coil20: Path
) -> None:
    client = make_client()
    v1 = base_world(client, coil20)
    teach(client, "toy", [coil20_triplet(coil20, 1, 5)])
    run_worker(client)
    held = version(client, v1 + 1)
    assert held["decision"] == "held", held["decision_reason"]
    assert "this view taught as the new category 'toy' looks like 'duck'" in held["decision_reason"]


def test_duck_views_taught_as_cat_are_held_as_a_move(
    make_client: Callable[..., TestClient], coil20: Path
) -> None:
    client = make_client()
    v1 = base_world(client, coil20)
    teach(client, "cat", [coil20_triplet(coil20, 1, s) for s in (1, 9, 17)])
    run_worker(client)
    held = version(client, v1 + 1)
    assert held["decision"] == "held", held["decision_reason"]
    assert "these 3 views taught as 'cat' look like 'duck'" in held["decision_reason"]
    assert [e["new"] for e in held["evaluation"]["look_alikes"]] == [False]
    # Activating it, as the reason offers, learns them as taught.
    r = client.post(f"/v1/models/{v1 + 1}/activate", headers=ADMIN)
    assert r.status_code == 200, r.text
    assert active_version(client) == v1 + 1


def test_new_objects_go_live_and_the_reason_says_promoted(
    make_client: Callable[..., TestClient], coil20: Path
) -> None:
    client = make_client()
    v1 = base_world(client, coil20)
    for n, (label, obj) in enumerate({"cup": 5, "box": 6}.items(), start=1):
        teach(client, label, [coil20_triplet(coil20, obj, s) for s in range(0, 2 * n * n, 2)])
        run_worker(client)
        new = version(client, v1 + n)
        assert new["decision"] == "promoted", new["decision_reason"]
        assert new["decision_reason"].startswith("promoted")
        assert new["evaluation"]["look_alikes"] == []
