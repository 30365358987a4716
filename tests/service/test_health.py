"""/readyz's learning field (service/api/routers/health.py) and its shared database check
(service/api/probes.py)."""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Callable

from fastapi.testclient import TestClient

from service.api import probes
from service.api.state import app_state
from storage import worker_repository
from tests.service.conftest import run_worker, service_of, teach_synthetic


def test_no_live_worker_degrades_learning_but_not_readiness(
    make_client: Callable[..., TestClient],
) -> None:
    client = make_client()  # a fleet API replica: no worker of its own, none running
    learning = client.get("/readyz").json()["learning"]
    assert learning["status"] == "degraded" and learning["workers_alive"] == 0
    assert learning["supervisor"] is None and "start a den3d worker" in learning["detail"]
    for category in (0, 1):
        teach_synthetic(client, category)
    run_worker(client)  # in-process: learns, but is not a heart-beating worker
    teach_synthetic(client, 2)
    app_state(client.app).live.learning_monitor.refresh()  # type: ignore[arg-type]
    r = client.get("/readyz")
    assert r.status_code == 200 and r.json()["status"] == "ready"  # recognize works
    learning = r.json()["learning"]
    assert learning["status"] == "degraded" and learning["jobs_queued"] == 1
    assert learning["oldest_queued_job_age_s"] >= 0
    assert "1 job(s) queued" in learning["detail"]
    # A worker's heartbeat anywhere in the fleet makes learning ok.
    with service_of(client).sessions.begin() as s:
        worker_repository.beat(s, "elsewhere:1", host="elsewhere", pid=1, state="idle")
    app_state(client.app).live.learning_monitor.refresh()  # type: ignore[arg-type]
    learning = client.get("/readyz").json()["learning"]
    assert (learning["status"], learning["workers_alive"], learning["detail"]) == ("ok", 1, None)
    assert 0 <= learning["read_age_s"] < 60


def test_concurrent_probes_share_one_database_check() -> None:
    calls: list[float] = []
    lock = threading.Lock()

    def slow_check() -> None:
        with lock:
            calls.append(time.monotonic())
        time.sleep(0.3)

    check = probes.ConnectivityCheck(slow_check, reuse_s=1.0)

    async def scenario() -> None:
        async def probes(n: int) -> list[bool]:
            return list(await asyncio.gather(*(check.ok() for _ in range(n))))

        assert await probes(100) == [True] * 100
        assert len(calls) == 1, "100 concurrent probes made one round trip, not 100"
        assert await probes(10) == [True] * 10 and len(calls) == 1  # the answer is reused
        await asyncio.sleep(1.05)
        assert await probes(10) == [True] * 10 and len(calls) == 2  # then checked again

    asyncio.run(scenario())
