"""Issue 17's findings that need a real ``den3d serve``: its thread pool, its sockets, its log.

One server per module (SQLite, no worker: jobs stay queued, which is what a waiting teach
needs); every request goes to 127.0.0.1, every wait has a deadline.
"""

from __future__ import annotations

import asyncio
import socket
import statistics
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from tests.faults.processes import ApiProcess, SqliteLockHolder, multipart, synthetic_triplet
from tests.service.conftest import READ, TEACH

WAITERS = 100  # past anyio's 40 threads: the old ?wait=true held one each (60 did not stall it yet)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ApiProcess]:
    tmp = tmp_path_factory.mktemp("security-server")
    api = ApiProcess(
        "api",
        database_url=f"sqlite:///{tmp / 'den3d.db'}",
        log_dir=tmp,
        env={"DEN3D_TEACH_WAIT_TIMEOUT_S": "25", "DEN3D_AUTH_FAILURES_PER_MINUTE": "100000"},
    )
    try:
        yield api.start()
    finally:
        api.cleanup()


def _db_path(server: ApiProcess) -> Path:
    return Path(server.env["DEN3D_DATABASE_URL"].removeprefix("sqlite:///"))


def test_a_401_is_answered_before_the_body_is_sent(server: ApiProcess) -> None:
    """Headers announcing 20 MB, not a byte of body: the key check answers at once."""
    with socket.create_connection(("127.0.0.1", server.port), timeout=10) as s:
        s.sendall(
            b"POST /v1/correct HTTP/1.1\r\nHost: 127.0.0.1\r\n"
            b"Content-Type: application/json\r\nContent-Length: 20000000\r\n\r\n["
        )
        t0 = time.monotonic()
        head = s.recv(4096)
        elapsed = time.monotonic() - t0
    assert head.startswith(b"HTTP/1.1 401"), head[:200]
    assert elapsed < 3.0


async def _waiting_teaches(url: str, n: int, stop: asyncio.Event) -> list[int]:
    views = synthetic_triplet(1)
    async with httpx.AsyncClient(base_url=url, timeout=60) as client:

        async def one(i: int) -> int:
            r = await client.post(
                "/v1/teach?wait=true",
                data={"label": f"waiter{i % 3}"},
                files=multipart(views),
                headers=TEACH,
            )
            return r.status_code

        tasks = [asyncio.create_task(one(i)) for i in range(n)]
        await stop.wait()
        for t in tasks:
            t.cancel()
        done = await asyncio.gather(*tasks, return_exceptions=True)
    return [d for d in done if isinstance(d, int)]


async def _probe(url: str) -> dict[str, list[float]]:
    timings: dict[str, list[float]] = {"401": [], "readyz": [], "models": []}
    async with httpx.AsyncClient(base_url=url, timeout=30) as client:
        for _ in range(10):
            for name, call in (
                ("401", lambda: client.get("/v1/models")),
                ("readyz", lambda: client.get("/readyz")),
                ("models", lambda: client.get("/v1/models", headers=READ)),
            ):
                t0 = time.monotonic()
                r = await call()
                timings[name].append(time.monotonic() - t0)
                assert r.status_code in (200, 401, 503), (name, r.status_code)
            await asyncio.sleep(0.1)
    return timings


def test_waiting_teaches_do_not_starve_auth_readiness_or_reads(server: ApiProcess) -> None:
    async def scenario() -> tuple[list[int], dict[str, list[float]]]:
        stop = asyncio.Event()
        waiters = asyncio.create_task(_waiting_teaches(server.url, WAITERS, stop))
        # Let every teach be stored and start waiting (no worker: they wait the full 25 s).
        await asyncio.sleep(6.0)
        timings = await _probe(server.url)
        stop.set()
        return await waiters, timings

    codes, timings = asyncio.run(scenario())
    assert all(code in (200, 202) for code in codes)  # none finished: they were cancelled
    print(  # shown with pytest -s: the figures quoted in issue 17's closing note
        f"{WAITERS} waiting teaches; medians (s): "
        + ", ".join(f"{n} {statistics.median(v):.4f}" for n, v in timings.items())
    )
    for name, values in timings.items():
        assert statistics.median(values) < 0.5, (name, values)


def test_a_lock_wait_that_runs_out_is_busy_not_an_outage(server: ApiProcess) -> None:
    holder = SqliteLockHolder(_db_path(server))
    holder.hold()
    try:
        with server.client() as client:
            r = client.post(
                "/v1/teach",
                data={"label": "locked"},
                files=multipart(synthetic_triplet(2)),
                headers=TEACH,
            )
    finally:
        holder.release()
    assert r.status_code == 503, r.text
    assert r.json()["title"] == "Database busy" and r.headers["Retry-After"] == "1"
    assert "retry" in r.json()["detail"]


def test_control_characters_in_a_path_reach_the_log_escaped(server: ApiProcess) -> None:
    with server.client() as client:
        r = client.get("/v1/jobs/%1b%5b2Jx%0aFAKE", headers=READ)
    assert r.status_code == 422
    time.sleep(0.5)
    log = server.log()
    assert "\x1b[2J" not in log
    assert "\nFAKE" not in log
