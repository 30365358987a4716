"""POST /v1/recognize/batch: several objects of one frame in one call, answered in order."""

from __future__ import annotations

from typing import Any

import numpy as np
from fastapi.testclient import TestClient

from models.evaluation.synthetic import FAMILIES, instance_points
from tests.faults.processes import synthetic_triplet
from tests.service.conftest import ADMIN, READ, b64, multipart
from tests.support.teaching import learned


def test_items_are_answered_in_order_with_per_item_errors(client: TestClient) -> None:
    learned(client)
    items: list[dict[str, Any]] = [
        {"views": b64(synthetic_triplet(1, 3))},
        {"views": ["not base64!", "x", "y"]},
        {"views": b64(synthetic_triplet(0, 3))},
        {"views": ["aGk=", "aGk=", "aGk="]},  # base64 of "hi": no image
        {},
        {"views": b64(synthetic_triplet(2, 3))[:2]},  # a camera dropped a frame: 2 views
    ]
    r = client.post("/v1/recognize/batch", json={"items": items, "top_k": 2}, headers=READ)
    assert r.status_code == 200, r.text
    out = r.json()["items"]
    assert len(out) == 6
    singles = [
        client.post("/v1/recognize", files=multipart(synthetic_triplet(c, 3)), headers=READ)
        for c in (1, 0)
    ]
    for got, single in zip([out[0], out[2]], singles, strict=True):
        assert got["error"] is None
        assert got["result"]["label"] == single.json()["label"]
        assert len(got["result"]["top_k"]) == 2 and got["result"]["recognition_id"]
        assert got["result"]["timings_ms"]["batch_size"] >= 2  # one backbone call for both
    assert out[1]["result"] is None and out[1]["error"]["status"] == 422
    assert out[1]["error"]["detail"].startswith("items[1]: views[0]: not valid base64")
    assert out[3]["error"]["status"] == 422 and out[3]["error"]["detail"].startswith("items[3]")
    assert "exactly one of views or points" in out[4]["error"]["detail"]
    assert out[5]["result"] is None and out[5]["error"]["status"] == 422
    assert out[5]["error"]["detail"] == (
        "items[5]: views: expected exactly 3 views (view_0, view_1, view_2), got 2"
    )
    # Every answered item was kept and can be corrected by its id.
    rec = out[0]["result"]["recognition_id"]
    assert client.get(f"/v1/recognitions/{rec}/views.png", headers=READ).status_code == 200


def test_point_clouds_and_limits(make_client: Any) -> None:
    client = make_client(max_batch_items=3)
    learned(client)
    family = next(iter(FAMILIES))
    cloud = instance_points(family, 0, view=0).astype(np.float32).tolist()
    r = client.post(
        "/v1/recognize/batch",
        json={"items": [{"points": cloud}, {"points": [[0.0, 0.0, 0.0]]}]},
        headers=READ,
    )
    assert r.status_code == 200, r.text
    first, second = r.json()["items"]
    assert first["result"]["label"] in {"ring", "box", "cone"}
    assert second["error"]["status"] in (413, 422) and "too few points" in second["error"]["detail"]
    too_many = {"items": [{"views": b64(synthetic_triplet(0))}] * 4}
    r = client.post("/v1/recognize/batch", json=too_many, headers=READ)
    assert r.status_code == 422 and "at most 3 items" in r.json()["detail"]
    assert client.post("/v1/recognize/batch", json={"items": []}, headers=READ).status_code == 422
    r = client.post("/v1/recognize/batch", json={"items": [{"views": []}], "x": 1}, headers=READ)
    assert r.status_code == 422
    # What the schema says (rows of 3 numbers, strings) is checked for the whole body.
    for item in ({"views": [1, 2, 3]}, {"points": [[0, 0]]}, {"points": [["1", 2, 3]]}):
        r = client.post("/v1/recognize/batch", json={"items": [item]}, headers=READ)
        assert r.status_code == 422, item
    assert client.post("/v1/recognize/batch", json={"items": [{}]}).status_code == 401
    r = client.post("/v1/recognize/batch", json={"items": [{}]}, headers=ADMIN)
    assert r.status_code == 200


def test_no_model_yet_is_one_409(client: TestClient) -> None:
    r = client.post(
        "/v1/recognize/batch", json={"items": [{"views": b64(synthetic_triplet(0))}]}, headers=READ
    )
    assert r.status_code == 409 and "teach" in r.json()["detail"]


def test_the_client_sends_views_and_clouds_in_one_call(client: TestClient) -> None:
    from service.cli.client import Den3dClient

    learned(client)
    family = next(iter(FAMILIES))
    den3d = Den3dClient(api_key=READ["Authorization"].split()[1], http=client)
    items = den3d.recognize_batch(
        [synthetic_triplet(1, 4), instance_points(family, 0, view=0).astype(np.float32)],
        top_k=1,
    )
    assert [i.error for i in items] == [None, None]
    assert items[0].result is not None and len(items[0].result.top_k) == 1
