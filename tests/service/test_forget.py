"""Forgetting examples: one teach's in one change and one version, a category's last ones forget
the category (and a model keeps two), on SQLite and PostgreSQL with the worker in-process."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest
from fastapi.testclient import TestClient

from service.cli import main
from tests.faults.processes import synthetic_triplet
from tests.service.conftest import ADMIN, READ, TEACH, b64, run_worker

ADMIN_KEY = ADMIN["Authorization"].split()[1]


def teach(client: TestClient, label: str, category: int, variants: range) -> dict[str, Any]:
    """One JSON teach of several triplets of one synthetic shape."""
    examples = [{"views": b64(synthetic_triplet(category, v))} for v in variants]
    r = client.post("/v1/teach", json={"label": label, "examples": examples}, headers=TEACH)
    assert r.status_code == 202, r.text
    return dict(r.json())


def versions(client: TestClient) -> list[int]:
    listed = client.get("/v1/models", headers=READ).json()["versions"]
    return sorted(v["version"] for v in listed)


def active(client: TestClient) -> dict[str, Any]:
    number = client.get("/v1/models", headers=READ).json()["active_version"]
    return dict(client.get(f"/v1/models/{number}", headers=READ).json())


def categories(client: TestClient) -> dict[str, int]:
    listed = client.get("/v1/categories", headers=READ).json()["categories"]
    return {c["name"]: c["example_count"] for c in listed}


def example_ids(client: TestClient, name: str) -> list[str]:
    page = client.get(f"/v1/categories/{name}/examples", headers=READ).json()
    return [e["id"] for e in page["examples"]]


def three_categories(client: TestClient) -> None:
    for i, label in enumerate(["ring", "box", "cone"]):
        teach(client, label, i, range(2))
    run_worker(client)


def test_a_five_triplet_teach_is_forgotten_in_one_change_and_one_version(
    client: TestClient,
) -> None:
    three_categories(client)
    before = versions(client)
    taught = teach(client, "kitty", 3, range(5))
    assert taught["examples_stored"] == 5 and taught["teach_id"]
    run_worker(client)
    learned = versions(client)
    assert len(learned) == len(before) + 1 and "kitty" in active(client)["categories"]
    listed = client.get("/v1/categories/kitty/examples", headers=READ).json()["examples"]
    assert {e["teach_id"] for e in listed} == {taught["teach_id"]}

    r = client.delete(f"/v1/teaches/{taught['teach_id']}", headers=ADMIN)
    assert r.status_code == 202, r.text
    change = r.json()["change"]
    assert change["kind"] == "forget_examples" and change["examples_affected"] == 5
    assert sorted(change["example_ids"]) == sorted(e["id"] for e in listed)
    assert run_worker(client) == 1  # one job
    after = versions(client)
    assert len(after) == len(learned) + 1  # one new version
    assert sorted(active(client)["categories"]) == ["box", "cone", "ring"]
    assert "kitty" not in categories(client)  # its last examples went: so did the category

    again = client.delete(f"/v1/teaches/{taught['teach_id']}", headers=ADMIN)
    assert again.status_code == 200 and again.json()["replayed"] is True
    assert run_worker(client) == 0 and versions(client) == after
    missing = client.delete("/v1/teaches/00000000-0000-4000-8000-000000000000", headers=ADMIN)
    assert missing.status_code == 404
    assert client.delete("/v1/teaches/bad%20id", headers=ADMIN).status_code == 422
    assert client.delete(f"/v1/teaches/{taught['teach_id']}", headers=TEACH).status_code == 403


def test_forgetting_one_teach_of_a_category_keeps_its_other_examples(
    client: TestClient,
) -> None:
    three_categories(client)
    first = set(example_ids(client, "ring"))
    more = teach(client, "ring", 0, range(2, 5))
    run_worker(client)
    assert categories(client)["ring"] == 5
    r = client.delete(f"/v1/teaches/{more['teach_id']}?wait=true", headers=ADMIN)
    assert r.status_code in (200, 202), r.text
    run_worker(client)
    assert set(example_ids(client, "ring")) == first
    assert "ring" in active(client)["categories"]


def test_a_replayed_teach_answers_its_teach_id(client: TestClient) -> None:
    examples = [{"views": b64(synthetic_triplet(0, 0))}]
    headers = {**TEACH, "Idempotency-Key": "teach-ring-once"}
    first = client.post("/v1/teach", json={"label": "ring", "examples": examples}, headers=headers)
    again = client.post("/v1/teach", json={"label": "ring", "examples": examples}, headers=headers)
    assert first.status_code == again.status_code == 202
    assert again.headers["Idempotent-Replayed"] == "true"
    assert again.json()["teach_id"] == first.json()["teach_id"] is not None


def test_forgetting_a_categorys_last_example_forgets_the_category(client: TestClient) -> None:
    """The last live example, forgotten alone, takes its category with it (``<=`` in
    service/runtime/changes.py: one forgotten of one left empties it)."""
    three_categories(client)
    first, last = example_ids(client, "cone")
    assert client.delete(f"/v1/examples/{first}", headers=ADMIN).status_code == 202
    assert categories(client)["cone"] == 1  # one of two: the category stays
    r = client.delete(f"/v1/examples/{last}", headers=ADMIN)
    assert r.status_code == 202, r.text
    assert "cone" not in categories(client)
    kinds = [c["kind"] for c in client.get("/v1/changes", headers=READ).json()["changes"]]
    assert kinds[:2] == ["forget_category", "forget_examples"]
    run_worker(client)
    assert sorted(active(client)["categories"]) == ["box", "ring"]
    # The name is free again: a later teach of it is a new category.
    teach(client, "cone", 2, range(2, 4))
    run_worker(client)
    assert categories(client)["cone"] == 2 and "cone" in active(client)["categories"]


def test_forgetting_the_last_examples_of_one_of_two_categories_is_refused(
    client: TestClient,
) -> None:
    """A model needs two categories: the 409 applies when forgetting examples would empty one
    (by example, by teach and by correction alike), and nothing is changed."""
    box = teach(client, "box", 1, range(2))
    teach(client, "ring", 0, range(2))
    run_worker(client)
    first, last = example_ids(client, "box")
    assert client.delete(f"/v1/examples/{first}", headers=ADMIN).status_code == 202
    r = client.delete(f"/v1/examples/{last}", headers=ADMIN)
    assert r.status_code == 409 and "two" in r.json()["detail"]
    r = client.delete(f"/v1/teaches/{box['teach_id']}", headers=ADMIN)
    assert r.status_code == 409 and "two" in r.json()["detail"]
    assert categories(client) == {"box": 1, "ring": 2}
    assert example_ids(client, "box") == [last]


def test_den3d_examples_forget_teach(
    client: TestClient, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """The CLI: a teach prints its teach id and the command that undoes it; that command is
    one change."""
    import service.cli.client as client_module

    class InProcess(client_module.Den3dClient):
        def __init__(self, url: str | None = None, api_key: str | None = None, **kw: Any) -> None:
            super().__init__(url, api_key, http=client, **kw)

    monkeypatch.setattr(client_module, "Den3dClient", InProcess)
    three_categories(client)
    taught = teach(client, "kitty", 3, range(3))
    run_worker(client)
    capsys.readouterr()

    def den3d(*args: str) -> tuple[int, str]:
        code = main([*args, "--key", ADMIN_KEY])
        return code, capsys.readouterr().out

    code, out = den3d("categories", "examples", "kitty")
    assert code == 0 and out.count(f"teach={taught['teach_id']}") == 3
    code, out = den3d("examples", "forget-teach", taught["teach_id"])
    assert code == 0 and out.startswith("change ") and "forget 3 examples of 'kitty'" in out
    run_worker(client)
    assert "kitty" not in categories(client)


def test_the_teach_answer_names_the_undo(
    make_client: Callable[..., TestClient],
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    tmp_path: Any,
) -> None:
    import service.cli.client as client_module

    client = make_client()

    class InProcess(client_module.Den3dClient):
        def __init__(self, url: str | None = None, api_key: str | None = None, **kw: Any) -> None:
            super().__init__(url, api_key, http=client, **kw)

    monkeypatch.setattr(client_module, "Den3dClient", InProcess)
    views = []
    for i, png in enumerate(synthetic_triplet(0, 0)):
        path = tmp_path / f"view_{i}.png"
        path.write_bytes(png)
        views.append(str(path))
    assert main(["teach", "ring", *views, "--key", ADMIN_KEY]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("stored 1 example of 'ring'; learning job ")
    assert out[1].startswith("  teach ") and "(undo: den3d examples forget-teach " in out[1]
