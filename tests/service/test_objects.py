"""recognize / teach / correct over HTTP, including every kind of bad input."""

from __future__ import annotations

import io
from collections.abc import Callable
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from PIL import Image
from sqlalchemy import select

from models.backbone import Backbone, build_backbone
from service.api.app import create_app
from service.learning.reembed import reembed_all
from service.settings import Settings
from storage.tables import Example
from tests.conftest import coil20_triplet
from tests.service.conftest import (
    ADMIN,
    KEYS,
    READ,
    TEACH,
    b64,
    multipart,
    run_worker,
    service_of,
)


def teach_json(client: TestClient, label: str, triplets: list[list[bytes]], **kw: object):  # type: ignore[no-untyped-def]
    body = {"label": label, "examples": [{"views": b64(t)} for t in triplets]}
    return client.post("/v1/teach", json=body, headers={**TEACH, **kw.get("headers", {})})  # type: ignore[dict-item]


def png(size: tuple[int, int] = (64, 64), colour: int = 128) -> bytes:
    buf = io.BytesIO()
    Image.new("L", size, colour).save(buf, format="PNG")
    return buf.getvalue()


def test_recognize_before_any_model_is_409_and_says_what_to_teach(
    client: TestClient, coil20: Path
) -> None:
    r = client.post("/v1/recognize", files=multipart(coil20_triplet(coil20, 1, 0)), headers=READ)
    assert r.status_code == 409
    assert r.headers["content-type"].startswith("application/problem+json")
    assert "teach at least two categories" in r.json()["detail"]
    teach_json(client, "cup", [coil20_triplet(coil20, 1, i) for i in range(3)])
    run_worker(client)
    r = client.post("/v1/recognize", files=multipart(coil20_triplet(coil20, 1, 0)), headers=READ)
    assert r.status_code == 409
    assert "teach a second category" in r.json()["detail"]


def test_teach_two_then_recognize_held_out(client: TestClient, coil20: Path) -> None:
    r1 = teach_json(client, "duck", [coil20_triplet(coil20, 1, i) for i in range(0, 12, 2)])
    assert r1.status_code == 202, r1.text
    assert r1.json()["examples_stored"] == 6 and r1.json()["category"] == "duck"
    run_worker(client)
    job = client.get(f"/v1/jobs/{r1.json()['job_id']}", headers=READ).json()
    assert job["status"] == "succeeded" and job["result_version"] is None
    assert "two categories" in job["message"]
    # multipart teach of the second category
    for i in range(0, 12, 2):
        r = client.post(
            "/v1/teach",
            data={"label": "car"},
            files=multipart(coil20_triplet(coil20, 3, i)),
            headers=TEACH,
        )
        assert r.status_code == 202, r.text
    assert run_worker(client) == 1  # teaches coalesce into one job
    # Held-out views (taught: starts 0..10; these: 12..17, i.e. 60-85 degrees, never seen).
    # A head learned from 5 training triplets per category is not certain on every unseen
    # angle (tiny-data training is sensitive to bit-level feature noise), so the pipeline is
    # checked on six views per category: at least five right, and every answer well formed.
    for obj, label in ((1, "duck"), (3, "car")):
        right = 0
        for start in range(12, 18):
            r = client.post(
                "/v1/recognize",
                json={"views": b64(coil20_triplet(coil20, obj, start)), "top_k": 2},
                headers=READ,
            )
            assert r.status_code == 200, r.text
            body = r.json()
            assert body["top_k"][0]["label"] == body["label"] and len(body["top_k"]) == 2
            # known comes from the version's calibrated novelty model (models/novelty.py);
            # these angles lie 10-35 degrees from every taught one, so some may ask.
            assert body["known"] is (body["novelty"] <= body["novelty_threshold"])
            assert body["model_version"] == 1 and body["recognition_id"]
            timings = body["timings_ms"]
            assert set(timings) == {
                "decode",
                "embed",
                "head",
                "novelty",
                "batch_queue",
                "batch_size",
                "store",
            }
            assert timings["batch_size"] >= 1 and all(v >= 0 for v in timings.values())
            right += body["label"] == label
        assert right >= 5, (label, right)
    cats = client.get("/v1/categories", headers=READ).json()["categories"]
    by_name = {c["name"]: c for c in cats}
    assert by_name["duck"]["example_count"] == 6 and by_name["car"]["example_count"] == 6
    assert {by_name["duck"]["output_index"], by_name["car"]["output_index"]} == {0, 1}


def test_idempotent_teach_stores_nothing_twice(client: TestClient, coil20: Path) -> None:
    triplets = [coil20_triplet(coil20, 2, i) for i in range(3)]
    key = {"Idempotency-Key": "robot-7-teach-0001"}
    first = teach_json(client, "cup", triplets, headers=key)
    again = teach_json(client, "cup", triplets, headers=key)
    assert first.status_code == again.status_code == 202
    assert again.json() == first.json()
    assert again.headers.get("idempotent-replayed") == "true"
    cats = client.get("/v1/categories", headers=READ).json()["categories"]
    assert cats[0]["example_count"] == 3
    other = teach_json(client, "mug", triplets, headers=key)
    assert other.status_code == 409
    assert "Idempotency-Key" in other.json()["detail"]


def test_teach_wait_returns_the_new_version(
    make_client: Callable[..., TestClient], coil20: Path
) -> None:
    client = make_client()
    teach_json(client, "a", [coil20_triplet(coil20, 4, i) for i in range(4)])
    # Run the worker in a thread so ?wait=true has something to wait for.
    import threading

    svc = service_of(client)
    done = threading.Event()

    def work() -> None:
        import time

        deadline = time.monotonic() + 60
        while not done.is_set() and time.monotonic() < deadline:
            run_worker(client, refresh=False)  # the waiting request must swap the head itself
            time.sleep(0.1)

    t = threading.Thread(target=work, daemon=True)
    t.start()
    try:
        r = client.post(
            "/v1/teach?wait=true",
            json={"label": "b", "examples": [{"views": b64(coil20_triplet(coil20, 5, 0))}]},
            headers=TEACH,
        )
    finally:
        done.set()
        t.join(timeout=30)
    assert r.status_code == 200, r.text
    assert r.json()["job"]["status"] == "succeeded"
    assert r.json()["job"]["result_version"] == 1
    # The answer means "served now": the very next recognize uses the new version.
    assert svc.registry.current is not None and svc.registry.current.version == 1
    rec = client.post(
        "/v1/recognize", json={"views": b64(coil20_triplet(coil20, 5, 1))}, headers=READ
    )
    assert rec.status_code == 200 and rec.json()["model_version"] == 1, rec.text


def test_correct_by_recognition_id(client: TestClient, coil20: Path) -> None:
    teach_json(client, "duck", [coil20_triplet(coil20, 1, i) for i in range(4)])
    teach_json(client, "car", [coil20_triplet(coil20, 3, i) for i in range(4)])
    run_worker(client)
    rec = client.post(
        "/v1/recognize", files=multipart(coil20_triplet(coil20, 6, 0)), headers=READ
    ).json()
    png_r = client.get(f"/v1/recognitions/{rec['recognition_id']}/views.png", headers=READ)
    assert png_r.status_code == 200 and png_r.headers["content-type"] == "image/png"
    assert Image.open(io.BytesIO(png_r.content)).size == (384, 128)
    r = client.post(
        "/v1/correct",
        json={"recognition_id": rec["recognition_id"], "label": "cat"},
        headers=TEACH,
    )
    assert r.status_code == 202, r.text
    assert r.json()["category"] == "cat" and r.json()["examples_stored"] == 1
    run_worker(client)
    models = client.get("/v1/models", headers=READ).json()
    assert models["versions"][0]["categories"] == ["car", "duck", "cat"]
    missing = client.post(
        "/v1/correct", json={"recognition_id": "nope", "label": "cat"}, headers=TEACH
    )
    assert missing.status_code == 404
    both = client.post(
        "/v1/correct",
        json={"recognition_id": "x", "views": b64(coil20_triplet(coil20, 6, 0)), "label": "c"},
        headers=TEACH,
    )
    assert both.status_code == 422


@pytest.mark.parametrize(
    ("kwargs", "status", "needle"),
    [
        ({"content": b"hello", "headers": {"Content-Type": "text/plain"}}, 415, "text/plain"),
        ({"content": b"{bad json", "headers": {"Content-Type": "application/json"}}, 422, "JSON"),
        ({"json": {"views": ["AAAA"]}}, 422, "exactly 3 views"),
        ({"json": {"views": ["!!!", "AAAA", "AAAA"]}}, 422, "base64"),
        ({"json": {"views": ["aGVsbG8=", "aGVsbG8=", "aGVsbG8="]}}, 422, "view_0"),
        ({"json": {"views": [], "extra": 1}}, 422, "extra"),
        ({"files": {"view_0": ("a.png", b"x", "image/png")}}, 422, "missing"),
    ],
)
def test_bad_recognize_input_is_a_clear_4xx(
    client: TestClient, kwargs: dict, status: int, needle: str
) -> None:
    kwargs = dict(kwargs)
    r = client.post("/v1/recognize", headers={**READ, **kwargs.pop("headers", {})}, **kwargs)
    assert r.status_code == status, r.text
    assert needle in r.json()["detail"]
    assert r.json()["status"] == status


def test_decompression_bomb_and_oversized_bodies(make_client: Callable[..., TestClient]) -> None:
    client = make_client(max_image_pixels=10_000, max_body_bytes=200_000)
    big = png((200, 200))
    r = client.post("/v1/recognize", files=multipart([big, big, big]), headers=READ)
    assert r.status_code == 422 and "pixels" in r.json()["detail"]
    r = client.post(
        "/v1/recognize",
        content=b"x" * 300_000,
        headers={**READ, "Content-Type": "application/json"},
    )
    assert r.status_code == 413


def test_bad_labels_are_rejected(client: TestClient) -> None:
    views = b64([png(), png(colour=10), png(colour=200)])
    for label in ["", " lead", "x" * 65, "a\tb", "<script>"]:
        r = client.post(
            "/v1/teach", json={"label": label, "examples": [{"views": views}]}, headers=TEACH
        )
        assert r.status_code == 422, (label, r.text)
    r = client.post(
        "/v1/teach", json={"label": "ok", "examples": [{"views": views}] * 65}, headers=TEACH
    )
    assert r.status_code == 422 and "at most" in r.json()["detail"]


def test_roles(client: TestClient) -> None:
    views = b64([png(), png(), png()])
    assert client.get("/v1/models").status_code == 401
    wrong = {"Authorization": "Bearer wrong-key-123"}
    assert client.get("/v1/models", headers=wrong).status_code == 401
    assert client.get("/v1/models", headers=READ).status_code == 200
    r = client.post("/v1/teach", json={"label": "a", "examples": [{"views": views}]}, headers=READ)
    assert r.status_code == 403 and "teach" in r.json()["detail"]
    assert client.post("/v1/models/1/activate", headers=TEACH).status_code == 403
    assert client.post("/v1/models/1/activate", headers=ADMIN).status_code == 404


@pytest.fixture(scope="module")
def stacked_backbone() -> Backbone:
    return build_backbone(image_size=128, num_threads=2, fusion="stacked")


def test_a_store_never_mixes_fusions_and_reembed_migrates_it(
    database_url: str,
    backbone: Backbone,
    stacked_backbone: Backbone,
    coil20: Path,
) -> None:
    """A store written by the paper's stacked fusion (every database from before fusions
    existed) read by the default per-view service: its head keeps serving with its own pipeline,
    the examples keep their identity until re-embedded (``den3d reembed`` by hand here; the
    worker does it itself otherwise: tests/service/test_upgrade.py), and the next head serves
    with the service's pipeline."""
    assert backbone.fusion.name == "per-view-max-colour"  # the service default
    old = Settings(database_url=database_url, api_keys=KEYS, view_fusion="stacked")
    with TestClient(
        create_app(old, backbone=stacked_backbone), base_url="http://localhost"
    ) as stacked:
        for obj, label in ((1, "duck"), (3, "car")):
            r = teach_json(
                stacked, label, [coil20_triplet(coil20, obj, i) for i in range(0, 12, 3)]
            )
            assert r.status_code == 202, r.text
        run_worker(stacked)
        old_identity = service_of(stacked).feature_identity
        assert service_of(stacked).registry.current is not None
    assert "order=v0,v1,v2" in old_identity

    settings = Settings(database_url=database_url, api_keys=KEYS)
    per_view = TestClient(create_app(settings, backbone=backbone), base_url="http://localhost")
    with per_view:
        svc = service_of(per_view)
        assert "fuse=view-max" in svc.feature_identity
        loaded = svc.registry.current  # the stacked head, served with the stacked pipeline
        assert loaded is not None and loaded.pipeline is not None
        assert loaded.pipeline.identity == old_identity
        r = per_view.post(
            "/v1/recognize", json={"views": b64(coil20_triplet(coil20, 1, 14))}, headers=READ
        )
        assert r.status_code == 200 and r.json()["label"] == "duck", r.text
        with svc.sessions() as session:
            identities = set(session.scalars(select(Example.feature_identity)))
        assert identities == {old_identity}  # stored examples keep what they were made with

        assert reembed_all(settings, svc.sessions) == 8
        with svc.sessions() as session:
            identities = set(session.scalars(select(Example.feature_identity)))
        assert identities == {svc.feature_identity}
        run_worker(per_view)
        loaded = svc.registry.current
        assert loaded is not None and loaded.version == 2 and loaded.pipeline is None
        for obj, label in ((1, "duck"), (3, "car")):
            r = per_view.post(
                "/v1/recognize",
                json={"views": b64(coil20_triplet(coil20, obj, 14))},
                headers=READ,
            )
            assert r.status_code == 200, r.text
            assert r.json()["label"] == label
