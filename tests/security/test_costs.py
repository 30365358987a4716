"""A cheap request cannot buy an expensive one: decode bounds, montages, the failed-key table,
and the smaller findings of the same probe (SQLite and PostgreSQL where storage is involved).

The connection-level bounds (slots after the body, the body idle timeout, closing after an
answer that left the body unread) are in ``test_connections.py``; metric labels in
``tests/service/test_metrics.py``.
"""

from __future__ import annotations

import base64
import contextlib
import io
import logging
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import pytest
from fastapi.testclient import TestClient
from PIL import Image

from service.runtime import kept_views
from service.security.auth import FailureLimiter
from service.security.rate_limit import KeyRateLimiter
from tests.faults.processes import synthetic_triplet
from tests.service.conftest import ADMIN, KEYS, READ, TEACH, multipart, run_worker, service_of


def _learned(client: TestClient) -> None:
    for label, category in (("ring", 0), ("box", 1)):
        for variant in range(2):
            r = client.post(
                "/v1/teach",
                data={"label": label},
                files=multipart(synthetic_triplet(category, variant)),
                headers=TEACH,
            )
            assert r.status_code == 202, r.text
    run_worker(client)


def _zero_png(side: int) -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", (side, side)).save(buf, format="PNG", optimize=True)
    return buf.getvalue()


# ---------------------------------------------------------------- decoding
def test_a_decompression_bomb_is_refused_before_it_is_decoded(
    make_client: Callable[..., TestClient],
) -> None:
    """Three 46 KB all-zero PNGs declaring 4000x4000: 422 at once (was 200 after seconds)."""
    client = make_client()
    bomb = _zero_png(4000)
    assert len(bomb) < 60_000
    started = time.perf_counter()
    r = client.post("/v1/recognize", files=multipart([bomb] * 3), headers=READ)
    assert r.status_code == 422, r.text
    assert "4000x4000" in r.json()["detail"] and "pixels" in r.json()["detail"]
    assert time.perf_counter() - started < 1.0


def test_a_batch_is_bounded_in_the_pixels_it_decodes(
    make_client: Callable[..., TestClient],
) -> None:
    per_item = 3 * 96 * 96  # synthetic_triplet's views
    client = make_client(max_batch_pixels=2 * per_item)
    _learned(client)
    views = [base64.b64encode(v).decode() for v in synthetic_triplet(1, 3)]
    r = client.post("/v1/recognize/batch", json={"items": [{"views": views}] * 4}, headers=READ)
    assert r.status_code == 200, r.text
    items = r.json()["items"]
    assert [i.get("result") is not None for i in items] == [True, True, False, False]
    for item in items[2:]:
        assert item["error"]["status"] == 422
        assert "DEN3D_MAX_BATCH_PIXELS" in item["error"]["detail"]


def test_a_kept_montage_is_rendered_once(
    make_client: Callable[..., TestClient], monkeypatch: pytest.MonkeyPatch
) -> None:
    """views.png of a recognition decodes its originals once, not on every call."""
    monkeypatch.setattr(kept_views, "MONTAGES", kept_views.MontageCache(8))
    client = make_client()
    _learned(client)
    r = client.post("/v1/recognize", files=multipart(synthetic_triplet(1, 5)), headers=READ)
    assert r.status_code == 200, r.text
    url = f"/v1/recognitions/{r.json()['recognition_id']}/views.png"
    first = client.get(url, headers=READ)
    assert first.status_code == 200 and first.headers["content-type"] == "image/png"
    for _ in range(3):
        again = client.get(url, headers=READ)
        assert again.content == first.content
    assert kept_views.MONTAGES.built == 1


# ---------------------------------------------------------------- what keys share
def _teach_with(client: TestClient, headers: dict[str, str], variant: int = 0) -> Any:
    return client.post(
        "/v1/teach",
        data={"label": "mug"},
        files=multipart(synthetic_triplet(2, variant)),
        headers={**headers, "Idempotency-Key": "robot-7-teach-1"},
    )


def test_an_idempotency_key_is_scoped_to_the_api_key_that_sent_it(
    make_client: Callable[..., TestClient],
) -> None:
    client = make_client()

    def stored() -> int:
        r = client.get("/v1/categories/mug/examples", headers=READ)
        return len(r.json()["examples"])

    first = _teach_with(client, TEACH)
    assert first.status_code == 202, first.text
    # Another API key, the same Idempotency-Key and body: its own request, not a replay.
    other = _teach_with(client, ADMIN)
    assert other.status_code == 202, other.text
    assert other.json()["teach_id"] != first.json()["teach_id"] and stored() == 2
    # A different body under the first key's Idempotency-Key is no 409 for another key: it
    # cannot learn that way which keys the first one used.
    assert _teach_with(client, ADMIN, 1).status_code == 409  # the admin key's own, reused
    third = make_client(api_keys=KEYS + ",teach:other-teach-key-0001")
    r = _teach_with(third, {"Authorization": "Bearer other-teach-key-0001"}, variant=1)
    assert r.status_code == 202, r.text
    # The key's owner still gets its replay.
    again = _teach_with(client, TEACH)
    assert again.status_code == 202 and again.json()["teach_id"] == first.json()["teach_id"]
    assert stored() == 3


def test_two_racing_requests_with_one_idempotency_key_get_one_answer(
    make_client: Callable[..., TestClient], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Both look for a stored answer before either has stored one (a barrier holds them
    there): one stores, the other's insert conflicts and it answers what the first stored."""
    client = make_client()
    service = service_of(client)
    barrier = threading.Barrier(2, timeout=10)
    original = service._replay
    looks: list[int] = []

    def replay(key: str, scope: str, digest: str) -> Any:
        found = original(key, scope, digest)
        if not looks:
            looks.append(1)
        elif len(looks) == 1:
            looks.append(2)
        if len(looks) <= 2 and found is None:
            with contextlib.suppress(threading.BrokenBarrierError):
                barrier.wait()
        return found

    monkeypatch.setattr(service, "_replay", replay)
    with ThreadPoolExecutor(2) as pool:
        answers = list(pool.map(lambda _: _teach_with(client, TEACH), range(2)))
    assert [a.status_code for a in answers] == [202, 202], [a.text for a in answers]
    assert answers[0].json()["job_id"] == answers[1].json()["job_id"]
    examples = client.get("/v1/categories/mug/examples", headers=READ).json()["examples"]
    assert len(examples) == 1


# ---------------------------------------------------------------- limiter tables
def _per_failure_s(limiter: FailureLimiter, clients: int, now: float) -> float:
    """Seconds per failure from ``clients`` new addresses (best of three rounds)."""
    best = float("inf")
    for round_ in range(3):
        started = time.perf_counter()
        for i in range(clients):
            limiter.record_failure(f"10.{round_}.{i // 256}.{i % 256}", now=now)
        best = min(best, (time.perf_counter() - started) / clients)
    return best


def test_a_failure_costs_the_same_whatever_the_table_holds() -> None:
    """16,000 addresses failing within one minute: each failure is O(1) (the table used to be
    rebuilt on every one past 10,000) and the table stays bounded."""
    big = FailureLimiter(per_minute=30, max_clients=10_000)
    for i in range(16_000):
        big.record_failure(f"172.16.{i // 256}.{i % 256}", now=1.0)
    assert len(big) == 10_000
    small = FailureLimiter(per_minute=30, max_clients=10_000)
    cost_big = _per_failure_s(big, 2_000, now=2.0)
    cost_small = _per_failure_s(small, 100, now=2.0)
    assert cost_big < 10 * cost_small + 20e-6, (cost_big, cost_small)
    assert len(big) == 10_000


def test_the_failed_key_table_keeps_its_promises() -> None:
    limiter = FailureLimiter(per_minute=3, max_clients=4)
    for _ in range(3):
        limiter.record_failure("203.0.113.9", now=0.0)
    assert limiter.blocked_for("203.0.113.9", now=10.0) == pytest.approx(50.0)
    for i in range(3):  # newer windows beside it: the oldest stays while the table has room
        limiter.record_failure(f"198.51.100.{i}", now=20.0)
    assert limiter.blocked_for("203.0.113.9", now=20.0) == pytest.approx(40.0)
    assert limiter.blocked_for("203.0.113.9", now=60.0) == 0.0  # its window ended
    limiter.record_failure("198.51.100.9", now=61.0)  # the ended window is dropped first
    assert len(limiter) == 4
    limiter.record_failure("198.51.100.10", now=62.0)  # full of live windows: the oldest goes
    assert len(limiter) == 4


def test_the_rate_table_is_bounded_at_o1_per_request() -> None:
    limiter = KeyRateLimiter(per_s=1.0, burst=2, max_keys=1_000)
    for i in range(5_000):
        limiter.wait_s(f"key-{i}", now=0.0)
    assert len(limiter) == 1_000
    assert limiter.wait_s("key-4999", now=0.0) == 0.0  # its second token
    assert limiter.wait_s("key-4999", now=0.0) == pytest.approx(1.0)  # kept: recently used
    limiter.wait_s("key-new", now=10.0)  # every other bucket has refilled: all dropped
    assert len(limiter) == 1


# ---------------------------------------------------------------- names
@pytest.mark.parametrize(
    ("method", "path", "body"),
    [
        ("GET", "/v1/categories/a%00b/examples", None),
        ("DELETE", "/v1/categories/a%00b", None),
        ("PATCH", "/v1/categories/a%00b", {"name": "mug"}),
        ("POST", "/v1/categories/a%00b/merge", {"into": "mug"}),
        ("PATCH", "/v1/categories/mug", {"name": "a\u0000b"}),
        ("POST", "/v1/categories/mug/merge", {"into": "a\u0000b"}),
        ("POST", "/v1/categories/mug/merge", {"into": "a\u001bb"}),
        ("GET", "/v1/categories/%20mug/examples", None),
    ],
)
def test_names_in_paths_and_bodies_are_validated_as_labels(
    make_client: Callable[..., TestClient], method: str, path: str, body: Any
) -> None:
    """A NUL in a name was a psycopg DataError (500) on PostgreSQL and a 404 on SQLite."""
    client = make_client()
    assert _teach_with(client, TEACH).status_code == 202
    r = client.request(method, path, json=body, headers=ADMIN)
    assert r.status_code == 422, r.text
    assert r.json()["detail"].startswith("label: "), r.text


# ---------------------------------------------------------------- small leaks and ambiguities
def _npy_with_header(header: str) -> bytes:
    body = header.encode("latin-1")
    pad = 64 - (10 + len(body) + 1) % 64
    body += b" " * pad + b"\n"
    return b"\x93NUMPY\x01\x00" + len(body).to_bytes(2, "little") + body + b"\x00" * 36


def test_a_hostile_npy_header_is_refused_without_echoing_the_parser(
    make_client: Callable[..., TestClient],
) -> None:
    client = make_client()
    hostile = "{'descr': f(), 'fortran_order': False, 'shape': (3, 3), }"
    for raw in (_npy_with_header(hostile), _npy_with_header("{'descr': '<f4'")):
        r = client.post(
            "/v1/recognize/cloud",
            content=raw,
            headers={**READ, "Content-Type": "application/x-npy"},
        )
        assert r.status_code == 422, r.text
        detail = r.json()["detail"]
        assert detail.startswith("not a .npy file") and "0x" not in detail and "<" not in detail


def test_a_boolean_top_k_is_refused(make_client: Callable[..., TestClient]) -> None:
    client = make_client()
    views = [base64.b64encode(v).decode() for v in synthetic_triplet(1)]
    for path, body in (
        ("/v1/recognize", {"views": views, "top_k": True}),
        ("/v1/recognize/batch", {"items": [{"views": views}], "top_k": True}),
        ("/v1/recognize/cloud", {"points": [[0.0, 0.0, 0.0]] * 40, "top_k": True}),
    ):
        r = client.post(path, json=body, headers=READ)
        assert r.status_code == 422 and "top_k" in r.json()["detail"], (path, r.text)


def test_a_field_sent_twice_is_refused(make_client: Callable[..., TestClient]) -> None:
    client = make_client()
    r = client.post(
        "/v1/teach",
        data={"label": ["cup", "car"]},
        files=multipart(synthetic_triplet(1)),
        headers=TEACH,
    )
    assert r.status_code == 422 and "'label' sent twice" in r.json()["detail"], r.text
    assert client.get("/v1/categories", headers=READ).json()["categories"] == []


def test_a_key_in_the_query_string_is_not_read_and_not_logged(
    make_client: Callable[..., TestClient], caplog: pytest.LogCaptureFixture
) -> None:
    client = make_client()
    r = client.get("/v1/models?api_key=admin-key-0000-0001")
    assert r.status_code == 401
    assert "never from the URL" in r.json()["detail"], r.text
    assert "admin-key-0000-0001" not in r.text
    with caplog.at_level(logging.INFO, logger="uvicorn.access"):
        # uvicorn's access-log call, as it makes it for every request
        logging.getLogger("uvicorn.access").info(
            '%s - "%s %s HTTP/%s" %d',
            "127.0.0.1:5000",
            "GET",
            "/v1/models?x=1&api_key=admin-key-0000-0001&token=t0k3n",
            "1.1",
            401,
        )
    line = caplog.records[-1].getMessage()
    assert "admin-key-0000-0001" not in line and "t0k3n" not in line
    assert "?x=1&api_key=[redacted]&token=[redacted]" in line


def test_every_answer_says_nosniff(make_client: Callable[..., TestClient]) -> None:
    client = make_client()
    answers = [
        client.get("/healthz"),
        client.get("/v1/models"),  # 401
        client.get("/v1/models", headers=READ),
        client.post("/v1/recognize", files=multipart(synthetic_triplet(1)), headers=READ),
        make_client(api_keys="").get("/v1/models", headers={"Host": "evil.example"}),  # 403
    ]
    for r in answers:
        assert r.headers.get("x-content-type-options") == "nosniff", (r.status_code, r.headers)


# ---------------------------------------------------------------- the body bound's edge
def test_a_declared_length_of_exactly_the_limit_plus_one_is_413(
    make_client: Callable[..., TestClient],
) -> None:
    client = make_client(max_body_bytes=4096)
    json_body = {**READ, "Content-Type": "application/json"}
    over = client.post("/v1/recognize", content=b" " * 4097, headers=json_body)
    assert over.status_code == 413, over.text
    assert "DEN3D_MAX_BODY_BYTES" in over.json()["detail"]
    at = client.post("/v1/recognize", content=b" " * 4096, headers=json_body)
    assert at.status_code == 422, at.text  # read and parsed: an empty body, not a size

    def chunks(n: int) -> Iterator[bytes]:  # no Content-Length: counted while it streams
        yield b" " * (n - 1)
        yield b" "

    streamed = client.post("/v1/recognize", content=chunks(4097), headers=json_body)
    assert streamed.status_code == 413, streamed.text
    streamed = client.post("/v1/recognize", content=chunks(4096), headers=json_body)
    assert streamed.status_code == 422, streamed.text
