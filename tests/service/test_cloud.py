"""recognize / teach from point clouds over HTTP: the three body formats and every bad input."""

from __future__ import annotations

import io
import json
from collections.abc import Callable

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from models.evaluation.synthetic import instance_points
from models.views import ViewTriplet
from tests.service.conftest import READ, TEACH, run_worker

OCTET = {"Content-Type": "application/octet-stream"}
NPY = {"Content-Type": "application/x-npy"}


def cloud(family: str, instance: int) -> np.ndarray:
    return instance_points(family, instance, view=0).astype(np.float32)


def raw(points: np.ndarray) -> bytes:
    return np.ascontiguousarray(points, dtype="<f4").tobytes()


def npy(array: np.ndarray, *, allow_pickle: bool = False) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=allow_pickle)
    return buf.getvalue()


def post(client: TestClient, path: str, fmt: str, points: np.ndarray, **kw: object):  # type: ignore[no-untyped-def]
    headers = dict(kw.pop("headers", {}))  # type: ignore[call-overload]
    params = kw.pop("params", None)
    if fmt == "octet":
        return client.post(path, content=raw(points), headers={**headers, **OCTET}, params=params)
    if fmt == "npy":
        return client.post(path, content=npy(points), headers={**headers, **NPY}, params=params)
    body = {"points": points.tolist(), **kw}
    return client.post(path, json=body, headers=headers, params=params)


def teach_two(client: TestClient) -> None:
    for family, fmt in (("chair", "octet"), ("torus", "npy")):
        for instance in range(4):
            r = post(
                client,
                "/v1/teach/cloud",
                fmt,
                cloud(family, instance),
                headers=TEACH,
                params={"label": family},
            )
            assert r.status_code == 202, r.text
            assert r.json()["category"] == family and r.json()["examples_stored"] == 1
    assert run_worker(client) >= 1


@pytest.mark.parametrize("fmt", ["octet", "npy", "json"])
def test_teach_then_recognize_held_out_clouds(client: TestClient, fmt: str) -> None:
    teach_two(client)
    # Unseen instances. A head learned from 4 clouds per family is not certain on every new
    # instance (tiny-data training is sensitive to bit-level feature noise: a CI run once
    # called one torus a chair), so check the pipeline on three and require two right.
    for family in ("chair", "torus"):
        right = 0
        for instance in (9, 10, 11):
            r = post(
                client,
                "/v1/recognize/cloud",
                fmt,
                cloud(family, instance),
                headers=READ,
                params={"top_k": 2},
            )
            assert r.status_code == 200, r.text
            body = r.json()
            assert body["top_k"][0]["label"] == body["label"] and len(body["top_k"]) == 2
            assert body["timings_ms"]["decode"] > 0 and body["recognition_id"]
            right += body["label"] == family
        assert right >= 2, (family, right)


def test_views_png_of_a_cloud_recognition_is_what_the_head_saw(client: TestClient) -> None:
    teach_two(client)
    points = cloud("chair", 8)
    rec = post(client, "/v1/recognize/cloud", "octet", points, headers=READ).json()
    r = client.get(f"/v1/recognitions/{rec['recognition_id']}/views.png", headers=READ)
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    shown = np.asarray(Image.open(io.BytesIO(r.content)))
    size = 128
    assert shown.shape == (size, 3 * size)
    expected = ViewTriplet.from_points(points.astype(np.float64), image_size=size).views
    for i in range(3):
        np.testing.assert_array_equal(shown[:, i * size : (i + 1) * size], expected[i])
    # A cloud recognition can be corrected by id like any other.
    r = client.post(
        "/v1/correct",
        json={"recognition_id": rec["recognition_id"], "label": "chair"},
        headers=TEACH,
    )
    assert r.status_code == 202, r.text


def test_json_teach_takes_the_label_from_the_body_and_structured_npy_works(
    client: TestClient,
) -> None:
    r = client.post(
        "/v1/teach/cloud", json={"label": "mug", "points": cloud("mug", 0).tolist()}, headers=TEACH
    )
    assert r.status_code == 202, r.text
    points = cloud("mug", 1)
    structured = np.zeros(
        len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")]
    )
    structured["x"], structured["y"], structured["z"] = points.T
    r = client.post(
        "/v1/teach/cloud",
        params={"label": "mug"},
        content=npy(structured),
        headers={**TEACH, **NPY},
    )
    assert r.status_code == 202, r.text
    cats = client.get("/v1/categories", headers=READ).json()["categories"]
    assert {c["name"]: c["example_count"] for c in cats} == {"mug": 2}


def test_idempotent_cloud_teach_replays_and_refuses_a_different_body(client: TestClient) -> None:
    key = {**TEACH, "Idempotency-Key": "robot-3-cloud-0001"}
    first = post(
        client, "/v1/teach/cloud", "octet", cloud("cup", 0), headers=key, params={"label": "cup"}
    )
    # The same points as JSON are the same request: the digest is over the values.
    again = post(client, "/v1/teach/cloud", "json", cloud("cup", 0), headers=key, label="cup")
    assert first.status_code == 202 and again.status_code == 202, again.text
    assert again.json()["job_id"] == first.json()["job_id"]
    assert again.headers.get("Idempotent-Replayed") == "true"
    other = post(
        client, "/v1/teach/cloud", "octet", cloud("cup", 1), headers=key, params={"label": "cup"}
    )
    assert other.status_code == 409, other.text
    cats = client.get("/v1/categories", headers=READ).json()["categories"]
    assert cats[0]["example_count"] == 1


def _object_npy() -> bytes:
    return npy(np.array([[1.0, 2.0, 3.0]] * 40, dtype=object), allow_pickle=True)


def _npy_header_only() -> bytes:
    return npy(np.zeros((100, 3), np.float32))[:200]


BAD_BODIES: list[tuple[str, str, Callable[[], bytes], int, str]] = [
    (
        "octet-not-multiple-of-12",
        "application/octet-stream",
        lambda: b"\0" * 50,
        422,
        "multiple of 12",
    ),
    ("octet-empty", "application/octet-stream", lambda: b"", 422, "too few points"),
    (
        "octet-too-few",
        "application/octet-stream",
        lambda: raw(np.random.rand(10, 3)),
        422,
        "too few points: got 10",
    ),
    (
        "octet-nan",
        "application/octet-stream",
        lambda: raw(np.vstack([np.random.rand(99, 3), [[np.nan, 0, 0]]])),
        422,
        "NaN or infinite",
    ),
    (
        "octet-inf",
        "application/octet-stream",
        lambda: raw(np.vstack([np.random.rand(99, 3), [[0, np.inf, 0]]])),
        422,
        "NaN or infinite",
    ),
    (
        "octet-degenerate",
        "application/octet-stream",
        lambda: raw(np.ones((100, 3))),
        422,
        "degenerate",
    ),
    ("npy-object", "application/x-npy", _object_npy, 422, "object arrays"),
    ("npy-wrong-shape", "application/x-npy", lambda: npy(np.random.rand(100, 4)), 422, "(N, 3)"),
    ("npy-1d", "application/x-npy", lambda: npy(np.random.rand(300)), 422, "(N, 3)"),
    (
        "npy-complex",
        "application/x-npy",
        lambda: npy(np.ones((100, 3), complex)),
        422,
        "floats or integers",
    ),
    (
        "npy-bool",
        "application/x-npy",
        lambda: npy(np.ones((100, 3), bool)),
        422,
        "floats or integers",
    ),
    (
        "npy-structured-no-z",
        "application/x-npy",
        lambda: npy(np.zeros(100, dtype=[("x", "<f4"), ("y", "<f4")])),
        422,
        "fields x, y, z",
    ),
    (
        "npy-structured-subarray",
        "application/x-npy",
        lambda: npy(np.zeros(100, dtype=[("x", "<f4", (2,)), ("y", "<f4"), ("z", "<f4")])),
        422,
        "scalar fields x, y, z",
    ),
    ("npy-garbage", "application/x-npy", lambda: b"not an npy file at all", 422, "not a .npy"),
    ("npy-npz", "application/x-npy", lambda: _npz(), 422, "not a .npy"),
    ("npy-truncated", "application/x-npy", _npy_header_only, 422, "cannot read the .npy"),
    (
        "npy-nan",
        "application/x-npy",
        lambda: npy(np.vstack([np.random.rand(99, 3), [[0, 0, np.nan]]])),
        422,
        "NaN or infinite",
    ),
    (
        "json-ragged",
        "application/json",
        lambda: json.dumps({"points": [[0, 0, 0]] * 40 + [[1, 2]]}).encode(),
        422,
        "points[40]: expected [x, y, z]",
    ),
    (
        "json-not-numbers",
        "application/json",
        lambda: json.dumps({"points": [["a", "b", "c"]] * 40}).encode(),
        422,
        "points",
    ),
    (
        "json-nan",
        "application/json",
        lambda: (
            '{"points": [' + ",".join(["[0.1, 0.2, 0.3]", "[NaN, 0, 1]"] * 20) + "]}"
        ).encode(),
        422,
        "NaN or infinite",
    ),
    (
        "json-unknown-field",
        "application/json",
        lambda: json.dumps({"points": [[0, 0, 0]], "colour": 1}).encode(),
        422,
        "colour",
    ),
    ("json-broken", "application/json", lambda: b'{"points": [[', 422, "not valid JSON"),
    ("wrong-media-type", "text/csv", lambda: b"0,0,0\n", 415, "not supported"),
    ("multipart", "multipart/form-data; boundary=x", lambda: b"--x--", 415, "not supported"),
]


def _npz() -> bytes:
    buf = io.BytesIO()
    np.savez(buf, points=np.random.rand(100, 3))
    return buf.getvalue()


@pytest.mark.parametrize("path", ["/v1/recognize/cloud", "/v1/teach/cloud?label=mug"])
def test_bad_cloud_bodies_get_a_clear_4xx(client: TestClient, path: str) -> None:
    for name, media, make, status, needle in BAD_BODIES:
        r = client.post(path, content=make(), headers={**TEACH, "Content-Type": media})
        assert r.status_code == status, (name, r.text)
        assert r.headers["content-type"].startswith("application/problem+json"), name
        assert needle in r.json()["detail"], (name, r.json()["detail"])


@pytest.mark.parametrize("fmt", ["octet", "npy", "json"])
def test_too_many_points_is_413_in_every_format(
    make_client: Callable[..., TestClient], fmt: str
) -> None:
    client = make_client(max_cloud_points=500)
    r = post(client, "/v1/recognize/cloud", fmt, np.random.rand(501, 3), headers=READ)
    assert r.status_code == 413, r.text
    assert "too many points: got 501, the limit is 500" in r.json()["detail"]
    r = post(client, "/v1/recognize/cloud", fmt, np.random.rand(500, 3), headers=READ)
    assert r.status_code == 409, r.text  # accepted as input; no model yet


def test_teach_cloud_label_rules_and_roles(client: TestClient) -> None:
    points = cloud("cup", 0)
    r = client.post("/v1/teach/cloud", content=raw(points), headers={**TEACH, **OCTET})
    assert r.status_code == 422 and "label" in r.json()["detail"]
    r = client.post(
        "/v1/teach/cloud",
        params={"label": "cup"},
        json={"label": "mug", "points": points.tolist()},
        headers=TEACH,
    )
    assert r.status_code == 422 and "differently" in r.json()["detail"]
    r = client.post(
        "/v1/teach/cloud", params={"label": " bad"}, content=raw(points), headers={**TEACH, **OCTET}
    )
    assert r.status_code == 422 and "label" in r.json()["detail"]
    r = client.post(
        "/v1/teach/cloud", params={"label": "cup"}, content=raw(points), headers={**READ, **OCTET}
    )
    assert r.status_code == 403
    r = client.post("/v1/recognize/cloud", content=raw(points), headers=OCTET)
    assert r.status_code == 401
    r = client.post(
        "/v1/recognize/cloud", content=raw(points), headers={**READ, **OCTET}, params={"top_k": 999}
    )
    assert r.status_code == 422 and "top_k" in r.json()["detail"]


def _mutated_npy(data: bytes, position: int, value: int) -> bytes:
    blob = bytearray(npy(np.random.default_rng(0).random((40, 3))))
    blob[position % len(blob)] = value
    return bytes(blob) + data


@pytest.mark.parametrize("media", ["application/octet-stream", "application/x-npy"])
def test_arbitrary_bodies_never_cause_a_server_error(client: TestClient, media: str) -> None:
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    bodies = st.one_of(
        st.binary(max_size=2048),
        st.builds(_mutated_npy, st.binary(max_size=64), st.integers(0, 400), st.integers(0, 255)),
    )

    @settings(
        max_examples=60,
        deadline=None,
        database=None,
        suppress_health_check=[HealthCheck.function_scoped_fixture],
    )
    @given(body=bodies)
    def check(body: bytes) -> None:
        r = client.post(
            "/v1/recognize/cloud", content=body, headers={**READ, "Content-Type": media}
        )
        # 409: valid input, but no model has been learned in this database
        assert r.status_code in (409, 413, 422), (r.status_code, r.text)

    check()
