"""Issue 12: undo as new versions (forget, rename, merge, forget examples) and candidates gated
on held-out rows, over HTTP on SQLite and PostgreSQL, with the worker run in-process."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from fastapi.testclient import TestClient
from sqlalchemy import func, select

from service.security.auth import key_id
from tests.conftest import coil20_triplet
from tests.faults.processes import synthetic_triplet
from tests.service.conftest import ADMIN, READ, TEACH, b64, multipart, run_worker, service_of
from tests.support.teaching import teach_synthetic

ADMIN_KEY = ADMIN["Authorization"].split()[1]


def teach(client: TestClient, label: str, triplets: list[list[bytes]]) -> dict[str, Any]:
    """One JSON teach of several triplets (multipart carries one)."""
    body = {"label": label, "examples": [{"views": b64(views)} for views in triplets]}
    r = client.post("/v1/teach", json=body, headers=TEACH)
    assert r.status_code == 202, r.text
    return dict(r.json())


def active(client: TestClient) -> dict[str, Any]:
    models = client.get("/v1/models", headers=READ).json()
    return dict(client.get(f"/v1/models/{models['active_version']}", headers=READ).json())


def recognize(client: TestClient, views: list[bytes]) -> str:
    r = client.post("/v1/recognize", files=multipart(views), headers=READ)
    assert r.status_code == 200, r.text
    return str(r.json()["label"])


def three_categories(client: TestClient) -> dict[str, Any]:
    for i, label in enumerate(["ring", "box", "cone"]):
        teach_synthetic(client, label, i)
    run_worker(client)
    return active(client)


def test_forget_category_is_a_new_version_and_idempotent(client: TestClient) -> None:
    v1 = three_categories(client)
    assert sorted(v1["categories"]) == ["box", "cone", "ring"]
    assert v1["decision"] == "promoted"

    r = client.delete("/v1/categories/cone", headers=ADMIN)
    assert r.status_code == 202, r.text
    change = r.json()["change"]
    assert change["kind"] == "forget_category" and change["examples_affected"] == 2
    assert change["requested_by"] == f"api:admin:key-{key_id(ADMIN_KEY)}"
    assert ADMIN_KEY not in r.text
    assert run_worker(client) == 1
    v2 = active(client)
    assert v2["version"] == v1["version"] + 1 and v2["parent_version"] == v1["version"]
    assert sorted(v2["categories"]) == ["box", "ring"]
    assert [c["id"] for c in v2["changes"]] == [change["id"]]
    assert v2["learned_by"] == change["requested_by"]
    assert v2["decision"] == "promoted" and "admin" in v2["decision_reason"]
    # History is kept: the old version still knows the category and can be activated again.
    old = client.get(f"/v1/models/{v1['version']}", headers=READ).json()
    assert "cone" in old["categories"]
    names = [c["name"] for c in client.get("/v1/categories", headers=READ).json()["categories"]]
    assert names == ["box", "ring"]
    for variant in range(3):
        assert recognize(client, synthetic_triplet(2, variant)) != "cone"

    again = client.delete("/v1/categories/cone", headers=ADMIN)
    assert again.status_code == 200 and again.json()["replayed"] is True
    assert again.headers["Idempotent-Replayed"] == "true"
    assert again.json()["change"]["id"] == change["id"]
    assert run_worker(client) == 0  # nothing new was queued
    # The name is free again: teaching it starts a new category.
    teach_synthetic(client, "cone", 2, n=1)
    run_worker(client)
    assert "cone" in active(client)["categories"]


def test_forget_with_purge_deletes_the_rows(client: TestClient) -> None:
    from storage.tables import Example

    three_categories(client)
    r = client.delete("/v1/categories/cone?purge=true", headers=ADMIN)
    assert r.status_code in (200, 202), r.text
    assert r.json()["change"]["purge"] is True
    run_worker(client)
    with service_of(client).sessions() as session:
        assert session.scalar(select(func.count(Example.id))) == 4  # only ring and box remain
    # Forgotten first, purged later: the tombstoned rows go then.
    assert client.delete("/v1/categories/box", headers=ADMIN).status_code == 409  # 2 left
    teach_synthetic(client, "cone", 2)
    run_worker(client)
    assert client.delete("/v1/categories/box", headers=ADMIN).status_code == 202
    run_worker(client)
    with service_of(client).sessions() as session:
        assert session.scalar(select(func.count(Example.id))) == 6  # box's 2 tombstoned
    r = client.delete("/v1/categories/box?purge=true", headers=ADMIN)
    assert r.status_code == 202 and r.json()["change"]["examples_affected"] == 2
    with service_of(client).sessions() as session:
        assert session.scalar(select(func.count(Example.id))) == 4
    again = client.delete("/v1/categories/box?purge=true", headers=ADMIN)
    assert again.status_code == 200 and again.json()["replayed"] is True
    run_worker(client)
    assert sorted(active(client)["categories"]) == ["cone", "ring"]


def test_a_model_keeps_two_categories(client: TestClient) -> None:
    teach_synthetic(client, "ring", 0)
    teach_synthetic(client, "box", 1)
    run_worker(client)
    r = client.delete("/v1/categories/box", headers=ADMIN)
    assert r.status_code == 409 and "two" in r.json()["detail"]
    r = client.post("/v1/categories/box/merge", json={"into": "ring"}, headers=ADMIN)
    assert r.status_code == 409


def test_destructive_operations_need_admin(client: TestClient) -> None:
    three_categories(client)
    assert client.delete("/v1/categories/cone", headers=TEACH).status_code == 403
    r = client.patch("/v1/categories/cone", json={"name": "x"}, headers=TEACH)
    assert r.status_code == 403
    assert client.delete("/v1/categories/nope", headers=ADMIN).status_code == 404
    r = client.patch("/v1/categories/cone", json={"name": ""}, headers=ADMIN)
    assert r.status_code == 422
    r = client.patch("/v1/categories/cone", json={"name": "~bad"}, headers=ADMIN)
    assert r.status_code == 422
    r = client.patch("/v1/categories/cone", json={"name": "box"}, headers=ADMIN)
    assert r.status_code == 409 and "merge" in r.json()["detail"]
    r = client.patch("/v1/categories/cone", json={"name": "BOX"}, headers=ADMIN)
    assert r.status_code == 409
    r = client.patch(
        "/v1/categories/cone", content=b"{", headers={**ADMIN, "content-type": "application/json"}
    )
    assert r.status_code in (400, 422) and r.json()["detail"]


def test_rename_and_merge(client: TestClient) -> None:
    three_categories(client)
    r = client.patch("/v1/categories/box", json={"name": "crate"}, headers=ADMIN)
    assert r.status_code == 202, r.text
    r = client.post("/v1/categories/cone/merge", json={"into": "ring"}, headers=ADMIN)
    assert r.status_code == 202, r.text
    assert run_worker(client) == 1  # both changes coalesce into one job and one version
    v = active(client)
    assert sorted(v["categories"]) == ["crate", "ring"]
    assert [c["kind"] for c in v["changes"]] == ["rename", "merge"]
    assert v["report"]["refit_categories"] == ["ring"]
    assert recognize(client, synthetic_triplet(1, 0)) == "crate"
    assert recognize(client, synthetic_triplet(2, 0)) == "ring"
    cats = {c["name"]: c for c in client.get("/v1/categories", headers=READ).json()["categories"]}
    assert cats["ring"]["example_count"] == 4 and "cone" not in cats
    again = client.patch("/v1/categories/box", json={"name": "crate"}, headers=ADMIN)
    assert again.status_code == 200 and again.json()["replayed"] is True
    again = client.post("/v1/categories/cone/merge", json={"into": "ring"}, headers=ADMIN)
    assert again.status_code == 200 and again.json()["replayed"] is True
    listed = client.get("/v1/changes", headers=READ).json()["changes"]
    assert [c["kind"] for c in listed] == ["merge", "rename"]
    assert all(c["applied_version"] == v["version"] for c in listed)


def test_examples_list_views_and_forget_one(client: TestClient) -> None:
    three_categories(client)
    page = client.get("/v1/categories/ring/examples", headers=READ).json()
    assert page["total"] == 2 and len(page["examples"]) == 2
    first = page["examples"][0]
    png = client.get(first["views_url"], headers=READ)
    assert png.status_code == 200 and png.content[:8] == b"\x89PNG\r\n\x1a\n"
    r = client.delete(f"/v1/examples/{first['id']}", headers=ADMIN)
    assert r.status_code == 202, r.text
    assert r.json()["change"]["example_ids"] == [first["id"]]
    run_worker(client)
    v = active(client)
    assert v["report"]["refit_categories"] == ["ring"]
    assert client.get("/v1/categories/ring/examples", headers=READ).json()["total"] == 1
    assert client.get(first["views_url"], headers=READ).status_code == 404
    again = client.delete(f"/v1/examples/{first['id']}", headers=ADMIN)
    assert again.status_code == 200 and again.json()["replayed"] is True
    assert client.delete("/v1/examples/not-an-id", headers=ADMIN).status_code == 404
    assert client.delete("/v1/examples/bad%20id", headers=ADMIN).status_code == 422


def test_forget_a_wrong_correction(client: TestClient) -> None:
    three_categories(client)
    r = client.post("/v1/recognize", files=multipart(synthetic_triplet(0, 5)), headers=READ)
    rec_id = r.json()["recognition_id"]
    recent = client.get("/v1/recognitions", headers=READ).json()["recognitions"]
    assert recent[0]["id"] == rec_id and recent[0]["known"] in (True, False)
    r = client.post("/v1/correct", json={"label": "box", "recognition_id": rec_id}, headers=TEACH)
    assert r.status_code == 202, r.text
    run_worker(client)
    box = client.get("/v1/categories/box/examples", headers=READ).json()
    assert [e["recognition_id"] for e in box["examples"]].count(rec_id) == 1
    r = client.delete(f"/v1/recognitions/{rec_id}/correction", headers=ADMIN)
    assert r.status_code in (200, 202), r.text
    run_worker(client)
    box = client.get("/v1/categories/box/examples", headers=READ).json()
    assert rec_id not in [e["recognition_id"] for e in box["examples"]]
    assert (
        client.delete(
            "/v1/recognitions/00000000-0000-4000-8000-000000000000/correction", headers=ADMIN
        ).status_code
        == 404
    )


def test_held_out_rows_are_never_trained_on(client: TestClient) -> None:
    from storage.tables import Example

    teach(client, "ring", [synthetic_triplet(0, v) for v in range(10)])
    teach(client, "box", [synthetic_triplet(1, v) for v in range(10)])
    teach(client, "cone", [synthetic_triplet(2, v) for v in range(3)])
    run_worker(client)
    v = active(client)
    # Every 5th example of a category is held out: 2 of ring's 10, 2 of box's, none of cone's 3.
    with service_of(client).sessions() as session:
        held = session.execute(select(Example.split, Example.learned_version)).all()
    assert sorted(s for s, _ in held).count("val") == 4
    assert all(lv is None for s, lv in held if s == "val")
    assert all(lv == v["version"] for s, lv in held if s == "train")
    assert v["report"]["n_train"] + v["report"]["n_val"] == 8 + 8 + 3  # held-out rows absent
    ev = v["evaluation"]
    assert ev["held_out_rows"] == 4
    assert ev["categories_without_held_out"] == ["cone"]
    assert set(ev["candidate"]["per_category"]) == {"ring", "box"}
    examples = client.get("/v1/categories/ring/examples?limit=500", headers=READ).json()
    assert sum(e["held_out"] for e in examples["examples"]) == 2


def test_manual_policy_keeps_candidates_until_an_admin_decides(make_client: Any) -> None:
    client = make_client(promotion_policy="manual")
    teach_synthetic(client, "ring", 0)
    teach_synthetic(client, "box", 1)
    run_worker(client)
    first = active(client)
    assert first["decision"] == "promoted"  # nothing to compare the first version with
    teach_synthetic(client, "cone", 2)
    job = client.get("/v1/jobs", headers=READ).json()["jobs"][0]
    run_worker(client)
    assert active(client)["version"] == first["version"]
    cand = client.get(f"/v1/models/{first['version'] + 1}", headers=READ).json()
    assert cand["decision"] == "candidate" and "manual" in cand["decision_reason"]
    done = client.get(f"/v1/jobs/{job['id']}", headers=READ).json()
    assert done["result_version"] == cand["version"] and "candidate" in done["message"]
    assert client.get("/v1/models", headers=READ).json()["versions"][0]["decision"] == "candidate"
    # Teaching more while it waits learns again on the active version: a sibling candidate.
    teach_synthetic(client, "cone", 2, n=1)
    run_worker(client)
    sibling = client.get(f"/v1/models/{cand['version'] + 1}", headers=READ).json()
    assert sibling["parent_version"] == first["version"] and sibling["decision"] == "candidate"
    r = client.post(f"/v1/models/{cand['version']}/discard", headers=ADMIN)
    assert r.status_code == 200 and r.json()["decision"] == "discarded"
    r = client.post(f"/v1/models/{sibling['version']}/activate", headers=ADMIN)
    assert r.status_code == 200, r.text
    assert r.json()["decision"] == "promoted" and "activated by" in r.json()["decision_reason"]
    assert client.post(f"/v1/models/{sibling['version']}/discard", headers=ADMIN).status_code == 409
    assert recognize(client, synthetic_triplet(2, 0)) == "cone"
    assert run_worker(client) == 0
    cone = client.get("/v1/categories/cone/examples", headers=READ).json()["examples"]
    assert all(e["learned_version"] == sibling["version"] for e in cone)


def test_metrics_count_decisions(make_client: Any) -> None:
    client = make_client(promotion_policy="manual")
    teach_synthetic(client, "ring", 0)
    teach_synthetic(client, "box", 1)
    run_worker(client)
    teach_synthetic(client, "cone", 2)
    run_worker(client)
    text = client.get("/metrics", headers=READ).text
    assert 'den3d_model_versions{decision="promoted"} 1.0' in text
    assert 'den3d_model_versions{decision="candidate"} 1.0' in text


def test_a_mislabelled_teach_is_held_with_real_coil_data(
    make_client: Callable[..., TestClient], coil20: Path
) -> None:
    """A new category taught with another category's views (COIL-20 duck views as "toy") is
    held by the auto policy: the old categories' held-out accuracy falls. Forgetting it then
    goes live.

    Every 2nd example is held out (not the default 5th), so each category has 5 held-out
    rows: one object under two names splits its rows between them, and with 2 held-out rows
    a category that split 1 / 1 is below the gate's 2-row evidence rule (which learned bytes
    land on which side of it was luck: the session-16 preset split them 1 / 1)."""
    client = make_client(holdout_every=2)
    objects = {"duck": 1, "car": 3, "cat": 4}
    for label, obj in objects.items():
        teach(client, label, [coil20_triplet(coil20, obj, s) for s in range(0, 20, 2)])
    run_worker(client)
    v1 = active(client)
    assert v1["evaluation"]["held_out_rows"] == 15
    teach(client, "toy", [coil20_triplet(coil20, 1, s) for s in range(1, 21, 2)])
    run_worker(client)
    held = client.get(f"/v1/models/{v1['version'] + 1}", headers=READ).json()
    assert active(client)["version"] == v1["version"], held["evaluation"]
    assert held["decision"] == "held", held["decision_reason"]
    # Either the old duck's held-out rows now go to "toy" (a drop of the old categories), or
    # toy's go to "duck" (a new category answered as an old one): the run decides which.
    ev = held["evaluation"]
    assert ev["old_drop_points"] > 5 or ev["confusions"][0]["answered_as"] == "duck"
    assert "duck" in held["decision_reason"]
    r = client.delete("/v1/categories/toy", headers=ADMIN)
    assert r.status_code in (200, 202), r.text
    run_worker(client)
    after = active(client)
    assert after["decision"] == "promoted" and "toy" not in after["categories"]
    assert after["parent_version"] == v1["version"]
    # A genuinely new object (COIL-20 object 5) is promoted.
    teach(client, "cup", [coil20_triplet(coil20, 5, s) for s in range(0, 20, 2)])
    run_worker(client)
    cup = active(client)
    assert "cup" in cup["categories"], cup["decision_reason"]


def test_changes_before_the_first_model_are_applied_by_it(client: TestClient) -> None:
    teach_synthetic(client, "ring", 0)
    r = client.patch("/v1/categories/ring", json={"name": "hoop"}, headers=ADMIN)
    assert r.status_code == 202, r.text  # no model yet: nothing to keep two categories for
    teach_synthetic(client, "box", 1)
    run_worker(client)
    v = active(client)
    assert sorted(v["categories"]) == ["box", "hoop"]
    assert [c["kind"] for c in v["changes"]] == ["rename"]
    examples = client.get("/v1/categories/hoop/examples", headers=READ).json()["examples"]
    assert all(e["learned_version"] == v["version"] for e in examples)
    assert run_worker(client) == 0


def test_shadow_scoring_compares_a_candidate_off_the_request_path(make_client: Any) -> None:
    client = make_client(promotion_policy="manual", shadow_fraction=1.0)
    teach_synthetic(client, "ring", 0)
    teach_synthetic(client, "box", 1)
    run_worker(client)
    teach_synthetic(client, "cone", 2)
    run_worker(client)
    candidate = client.get("/v1/models", headers=READ).json()["versions"][0]
    assert candidate["decision"] == "candidate"
    for variant in range(4):
        recognize(client, synthetic_triplet(variant % 2, variant))
    service_of(client).recognition_log.flush()
    shadow = client.get(f"/v1/models/{candidate['version']}", headers=READ).json()["shadow"]
    assert shadow["compared"] == 4 and shadow["active_version"] == candidate["parent_version"]
    assert 0.0 <= shadow["agreement"] <= 1.0
    # The active version is not shadowed against itself.
    first = client.get(f"/v1/models/{candidate['parent_version']}", headers=READ).json()
    assert first["shadow"] is None


def test_retention_keeps_the_newest_weights_and_pins_and_refuses_a_pruned_rollback(
    make_client: Any,
) -> None:
    client = make_client(version_keep_weights=1)
    teach_synthetic(client, "ring", 0)
    teach_synthetic(client, "box", 1)
    run_worker(client)
    v1 = active(client)["version"]
    r = client.post(f"/v1/models/{v1}/pin", headers=ADMIN)
    assert r.status_code == 200 and r.json()["pinned"] is True
    assert client.post(f"/v1/models/{v1}/pin", headers=TEACH).status_code == 403  # admin only
    teach_synthetic(client, "cone", 2)
    run_worker(client)
    v2 = active(client)["version"]
    teach_synthetic(client, "cone", 2, n=1)
    run_worker(client)
    v3 = active(client)["version"]
    assert v1 < v2 < v3
    listed = {m["version"]: m for m in client.get("/v1/models", headers=READ).json()["versions"]}
    assert listed[v1]["pruned_at"] is None and listed[v1]["pinned"] is True
    assert listed[v2]["pruned_at"] is not None and listed[v2]["pinned"] is False
    assert listed[v3]["pruned_at"] is None
    # A pruned version keeps its record, and says why it cannot be rolled back to.
    detail = client.get(f"/v1/models/{v2}", headers=READ).json()
    assert sorted(detail["categories"]) == ["box", "cone", "ring"] and detail["report"]
    r = client.post(f"/v1/models/{v2}/activate", headers=ADMIN)
    assert r.status_code == 409 and "retention policy" in r.json()["detail"]
    assert client.post(f"/v1/models/{v2}/pin", headers=ADMIN).status_code == 409
    # The pinned one still rolls back.
    r = client.post(f"/v1/models/{v1}/activate", headers=ADMIN)
    assert r.status_code == 200, r.text
    r = client.delete(f"/v1/models/{v1}/pin", headers=ADMIN)
    assert r.status_code == 200 and r.json()["pinned"] is False
    assert client.post("/v1/models/999/pin", headers=ADMIN).status_code == 404


def _blocks(client: TestClient) -> dict[str, Any]:
    version = service_of(client).registry.current
    assert version is not None and version.novelty is not None
    return version.novelty.blocks()


def test_a_version_keeps_unchanged_novelty_blocks_and_never_a_forgotten_example(
    client: TestClient,
) -> None:
    # Issue 13 (scale): a version's novelty bank reuses the parent's block of every category
    # the task did not change, so the cost of a fit follows what changed.
    v1 = three_categories(client)
    assert v1["report"]["novelty_bank"] == {"kept_categories": 0, "drawn_categories": 3}
    first = _blocks(client)
    teach_synthetic(client, "disc", 3)
    run_worker(client)
    assert active(client)["report"]["novelty_bank"] == {"kept_categories": 3, "drawn_categories": 1}
    second = _blocks(client)
    for name in ("ring", "box", "cone"):
        assert second[name].ids == first[name].ids
        assert (second[name].rows == first[name].rows).all()
        assert (second[name].halves == first[name].halves).all()
    r = client.post(
        "/v1/teach", data={"label": "ring"}, files=multipart(synthetic_triplet(0, 5)), headers=TEACH
    )
    assert r.status_code == 202, r.text
    run_worker(client)  # a refined category is drawn again, with its new example
    assert active(client)["report"]["novelty_bank"] == {"kept_categories": 3, "drawn_categories": 1}
    assert len(_blocks(client)["ring"].ids or ()) == 3
    gone = client.get("/v1/categories/ring/examples", headers=READ).json()["examples"][0]["id"]
    assert client.delete(f"/v1/examples/{gone}", headers=ADMIN).status_code == 202
    run_worker(client)  # changes draw every block afresh
    assert active(client)["report"]["novelty_bank"] == {"kept_categories": 0, "drawn_categories": 4}
    teach_synthetic(client, "edge", 4)
    run_worker(client)
    assert active(client)["report"]["novelty_bank"] == {"kept_categories": 4, "drawn_categories": 1}
    banked = [i for block in _blocks(client).values() for i in block.ids or ()]
    assert gone not in banked and len(banked) == len(set(banked)) == 2 * 5
