"""Per-key rate limit: DEN3D_RATE_LIMIT_PER_KEY requests per second per key, the excess
answered 429 + Retry-After before the body is read (service/security/rate_limit.py)."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient

from service.cli.client import Den3dClient
from service.security.rate_limit import KeyRateLimiter, retry_after_s
from tests.service.conftest import READ, TEACH
from tests.support.server import Server


def test_a_bucket_lets_a_burst_through_then_refills_at_the_rate() -> None:
    limiter = KeyRateLimiter(per_s=2.0, burst=3)
    assert [limiter.wait_s("a", now=100.0) for _ in range(3)] == [0.0, 0.0, 0.0]
    assert limiter.wait_s("a", now=100.0) == pytest.approx(0.5)  # one token every 0.5 s
    assert limiter.wait_s("b", now=100.0) == 0.0  # another key has its own bucket
    assert limiter.wait_s("a", now=100.5) == 0.0  # refilled one
    assert limiter.wait_s("a", now=100.5) == pytest.approx(0.5)
    # Idle long enough, the bucket is full again, never fuller than the burst.
    assert [limiter.wait_s("a", now=200.0) for _ in range(4)][-1] == pytest.approx(0.5)


def test_refused_requests_do_not_spend_tokens_they_did_not_get() -> None:
    limiter = KeyRateLimiter(per_s=1.0, burst=1)
    assert limiter.wait_s("a", now=0.0) == 0.0
    for _ in range(10):  # hammering while empty does not push the next token further away
        assert limiter.wait_s("a", now=0.5) == pytest.approx(0.5)
    assert limiter.wait_s("a", now=1.0) == 0.0


def test_defaults_off_and_burst_of_one_second() -> None:
    off = KeyRateLimiter(per_s=0.0)
    assert not off.enabled and all(off.wait_s("a") == 0.0 for _ in range(1000))
    assert len(off) == 0  # nothing is tracked when off
    assert KeyRateLimiter(per_s=30.0).burst == 30.0
    assert KeyRateLimiter(per_s=0.2).burst == 1.0
    assert [retry_after_s(w) for w in (0.01, 1.0, 1.2)] == [1, 1, 2]


def test_the_table_of_keys_is_bounded() -> None:
    limiter = KeyRateLimiter(per_s=1.0, burst=1, max_keys=10)
    for i in range(10):
        limiter.wait_s(f"k{i}", now=0.0)
    limiter.wait_s("late", now=5.0)  # the first ten refilled long ago: dropped
    assert len(limiter) == 1


def test_each_key_is_limited_on_its_own_before_the_body_is_read(
    make_client: Callable[..., TestClient],
) -> None:
    client = make_client(rate_limit_per_key=0.001, rate_limit_burst=2)
    codes = [client.get("/v1/models", headers=READ).status_code for _ in range(3)]
    assert codes == [200, 200, 429]
    refused = client.get("/v1/models", headers=READ)
    assert refused.status_code == 429 and int(refused.headers["Retry-After"]) > 60
    detail = refused.json()["detail"]
    assert "DEN3D_RATE_LIMIT_PER_KEY" in detail and "read-key" not in detail
    # A refused recognize is answered without parsing its (broken) body.
    broken = client.post(
        "/v1/recognize", content=b"{" * 100_000, headers={**READ, "Content-Type": "image/png"}
    )
    assert broken.status_code == 429
    assert client.get("/v1/models", headers=TEACH).status_code == 200  # another key
    assert client.get("/healthz").status_code == 200  # probes check no key
    assert client.get("/v1/models", headers={"Authorization": "Bearer nope"}).status_code == 401
    metrics = client.get("/metrics").text
    assert "den3d_rate_limited_total 3.0" in metrics


def test_open_mode_shares_one_bucket(make_client: Callable[..., TestClient]) -> None:
    client = make_client(api_keys="", rate_limit_per_key=0.001, rate_limit_burst=1)
    assert [client.get("/v1/models").status_code for _ in range(2)] == [200, 429]


@pytest.fixture(scope="module")
def limited_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    tmp = tmp_path_factory.mktemp("rate-limit-server")
    env = {"DEN3D_RATE_LIMIT_PER_KEY": "1", "DEN3D_RATE_LIMIT_BURST": "1"}
    srv = Server(tmp / "den3d.db", tmp / "server.log", env=env)
    srv.start()
    yield srv
    srv.stop()


def test_the_client_waits_what_retry_after_asks_and_gets_through(
    limited_server: Server, tmp_path: Path
) -> None:
    key = "e2e-read-key-00001"
    with Den3dClient(limited_server.url, key, timeout_s=30) as den3d:
        den3d.models()  # spends the one token
        started = time.monotonic()
        assert den3d.models().versions == []  # 429 Retry-After: 1, then answered
        waited = time.monotonic() - started
    assert 0.9 <= waited < 10
    raw = [
        httpx.get(
            f"{limited_server.url}/v1/models", headers={"Authorization": f"Bearer {key}"}
        ).status_code
        for _ in range(2)
    ]
    assert 429 in raw
    assert key not in limited_server.log.read_text()
