"""The database goes away under a running API replica and worker, then comes back.

PostgreSQL: the processes reach it through a TCP proxy in this test; stopping the proxy cuts
every connection and refuses new ones. SQLite: a child process takes the database file's
exclusive lock and holds it (what a backup tool or a stuck process would do); ``kill -9`` on it
gives the file back. Neither process under test is restarted: they must recover by themselves.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import pytest
from sqlalchemy.engine import make_url

from models.backbone import Backbone
from tests.faults.conftest import Fleet, Seeder, db_state
from tests.faults.processes import (
    ApiProcess,
    Den3dProcess,
    SqliteLockHolder,
    TcpProxy,
    multipart,
    synthetic_triplet,
    wait_until,
)
from tests.service.conftest import READ, TEACH

pytestmark = [pytest.mark.faults, pytest.mark.timeout(300)]

Outage = Callable[[bool], None]
Files = dict[str, tuple[str, bytes, str]]


@contextmanager
def outage_switch(database_url: str) -> Iterator[tuple[str, Outage]]:
    """(URL the processes use, ``down(True|False)``) for this database."""
    url = make_url(database_url)
    if url.get_backend_name() == "sqlite":
        holder = SqliteLockHolder(Path(str(url.database)))

        def sqlite_down(down: bool) -> None:
            holder.hold() if down else holder.release()

        try:
            yield database_url, sqlite_down
        finally:
            holder.release()
        return
    proxy = TcpProxy((url.host or "127.0.0.1", url.port or 5432)).start()

    def pg_down(down: bool) -> None:
        proxy.stop() if down else proxy.start()

    try:
        yield url.set(host="127.0.0.1", port=proxy.port).render_as_string(False), pg_down
    finally:
        proxy.close()


def _start_a_default_and_a_strict_replica(fleet: Fleet, url: str) -> tuple[ApiProcess, ApiProcess]:
    # Two replicas started together: the default one serves stale heads, the strict one
    # (DEN3D_SERVE_STALE_ON_DB_ERROR=false) refuses to recognize without its database.
    api = fleet.api(database_url=url, start=False)
    strict = fleet.api(
        "api-strict",
        database_url=url,
        start=False,
        env={"DEN3D_SERVE_STALE_ON_DB_ERROR": "false"},
    )
    for proc in (api, strict):
        Den3dProcess.start(proc)
    for proc in (api, strict):
        proc.wait_healthy()
    return api, strict


def _while_the_database_is_down(
    client: httpx.Client, strict_client: httpx.Client, views: Files, v1: int
) -> None:
    ready = wait_until(
        lambda: (r := client.get("/readyz")).status_code == 503 and r, 30, "readyz 503"
    )
    assert isinstance(ready, httpx.Response) and ready.json()["database"] is False
    assert client.get("/healthz").status_code == 200  # alive, just not ready
    for _ in range(3):  # keeps answering from the head it has loaded
        r = client.post("/v1/recognize", files=views, headers=READ)
        assert r.status_code == 200, r.text
        assert r.json()["model_version"] == v1 and r.json()["label"] == "cat0"
    # Nothing can be kept for `correct`: once the registry's poll or the write-behind
    # store (service/runtime/recognition_log.py) has seen the outage, answers carry no id.
    wait_until(
        lambda: (
            client.post("/v1/recognize", files=views, headers=READ).json()["recognition_id"] is None
        ),
        10,
        "recognize to stop promising ids it cannot keep",
    )
    refused = strict_client.post("/v1/recognize", files=views, headers=READ)
    assert refused.status_code == 503 and int(refused.headers["Retry-After"]) > 0
    taught = client.post(
        "/v1/teach",
        data={"label": "cat2"},
        files=multipart(synthetic_triplet(2, 0)),
        headers=TEACH,
    )
    assert taught.status_code == 503, taught.text
    assert int(taught.headers["Retry-After"]) > 0
    assert taught.headers["content-type"].startswith("application/problem+json")
    jobs = client.get("/v1/jobs", headers=READ)
    assert jobs.status_code == 503, jobs.text


def _once_the_database_is_back(
    client: httpx.Client, strict_client: httpx.Client, views: Files
) -> None:
    wait_until(lambda: client.get("/readyz").status_code == 200, 30, "readyz 200 again")
    taught = client.post(
        "/v1/teach",
        data={"label": "cat2"},
        files=multipart(synthetic_triplet(2, 0)),
        headers=TEACH,
    )
    assert taught.status_code == 202, taught.text
    job_id = taught.json()["job_id"]
    # The worker lived through the outage and learns the new category.
    job = wait_until(
        lambda: (
            (j := client.get(f"/v1/jobs/{job_id}", headers=READ).json())["status"]
            in ("succeeded", "failed")
            and j
        ),
        90,
        "the job after the outage",
    )
    assert isinstance(job, dict) and job["status"] == "succeeded", job
    wait_until(
        lambda: client.get("/readyz").json()["active_version"] == job["result_version"],
        10,
        "the replica to load the new version",
    )
    rec = client.post("/v1/recognize", files=multipart(synthetic_triplet(2, 3)), headers=READ)
    assert rec.status_code == 200 and rec.json()["recognition_id"] is not None
    wait_until(lambda: strict_client.get("/readyz").status_code == 200, 30, "strict ready")
    assert strict_client.post("/v1/recognize", files=views, headers=READ).status_code == 200


def test_database_outage_readyz_503_recognize_serves_teach_503_then_recovers(
    fleet: Fleet, seeder: Seeder, backbone: Backbone
) -> None:
    seeder.teach(0)
    seeder.teach(1)
    v1 = seeder.learn()
    with outage_switch(fleet.database_url) as (url, down):
        api, strict = _start_a_default_and_a_strict_replica(fleet, url)
        worker = fleet.worker(database_url=url)
        client, strict_client = api.client(), strict.client()
        views = multipart(synthetic_triplet(0, 4))
        assert client.get("/readyz").status_code == 200
        ok = client.post("/v1/recognize", files=views, headers=READ)
        assert ok.status_code == 200 and ok.json()["recognition_id"] is not None

        down(True)
        _while_the_database_is_down(client, strict_client, views, v1)

        down(False)
        _once_the_database_is_back(client, strict_client, views)
        client.close()
        strict_client.close()
        assert api.alive() and strict.alive() and worker.alive()
    state = db_state(seeder.sessions(), backbone.identity)
    assert state.stored["cat2"] == 1 and state.pending == 0
